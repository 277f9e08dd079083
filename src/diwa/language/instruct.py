"""From a user's free-text instruction to what the planner reads and the skill whose scene and success it runs in.

`diwa instruct "open the drawer"` embeds the text with the frozen encoder, checks that it is close to some
phrasing the planner was trained or evaluated on (an unrelated request is refused, not guessed), and picks the
skill whose phrasings' mean lies nearest in the planner's own instruction projection (the LDA that tells the
skills apart: raw cosine puts "open" and "close the drawer" at 0.9).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from diwa.errors import ConfigError, DataError
from diwa.language.flat import InstructionProjection

# Held-out phrasings lie at cosine >= 0.58 from their nearest training phrasing; unrelated requests ("make me a
# sandwich", "stack the blocks", "what is the weather today") at 0.12-0.50 from every known phrasing.
MIN_SIMILARITY = 0.55


@dataclass(frozen=True)
class KnownPhrasings:
    """The phrasings embed_instructions cached: pooled embeddings (N, E), their skill (N,) and text (N,)."""

    pooled: np.ndarray
    skill: np.ndarray
    text: np.ndarray

    @classmethod
    def load(cls, path: str | Path) -> KnownPhrasings:
        """embed_instructions' table at `path` (a DataError naming the stage when it is missing)."""
        if not Path(path).exists():
            raise DataError(f"{path} is missing: run `dvc repro language/dvc.yaml:embed_instructions`")
        with np.load(path) as table:
            return cls(table["pooled"].astype(np.float32), table["skill"], table["text"])


@dataclass(frozen=True)
class SkillMatch:
    """Which skill an instruction asks for: the skill, and the closest known phrasing with its cosine."""

    skill: str
    closest: str
    similarity: float


def read_instruction(text: str) -> str:
    """The instruction with its whitespace collapsed; a ConfigError when nothing is left."""
    cleaned = " ".join(str(text).split())
    if not cleaned:
        raise ConfigError("the instruction is empty: say what the robot should do, e.g. \"open the drawer\"")
    return cleaned


def match_skill(pooled: np.ndarray, known: KnownPhrasings, projection: InstructionProjection | None,
                skills: Sequence[str], min_similarity: float = MIN_SIMILARITY) -> SkillMatch:
    """The skill of `skills` one pooled embedding (E,) asks for; a ConfigError when no known phrasing is within
    `min_similarity` (cosine). Nearest skill mean in the projection's space, else by the closest phrasing."""
    inside = np.isin(known.skill, list(skills))
    if not inside.any():
        raise DataError(f"the instruction table has no phrasings of {list(skills)}: re-run embed_instructions")
    cosine = known.pooled[inside] @ pooled  # (N,) rows are unit vectors
    best = int(np.argmax(cosine))
    closest, similarity = str(known.text[inside][best]), float(cosine[best])
    if similarity < min_similarity:
        raise ConfigError(f"the instruction matches none of the planner's skills ({', '.join(skills)}): the closest "
                          f"it knows is {closest!r} (cosine {similarity:.2f} < {min_similarity:.2f})")
    if projection is None:
        return SkillMatch(str(known.skill[inside][best]), closest, similarity)
    projected = projection(known.pooled[inside])  # (N, P)
    means = np.stack([projected[known.skill[inside] == s].mean(0) for s in skills])  # (S, P)
    distance = np.linalg.norm(means - projection(pooled[None]), axis=1)  # (S,)
    return SkillMatch(str(skills[int(np.argmin(distance))]), closest, similarity)


def planner_text(projection: InstructionProjection | None, tokens: torch.Tensor, mask: torch.Tensor,
                 pooled: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """What the planner reads for B instructions: the encoder's tokens (B, L, E) and mask (B, L), or, with the
    projection its checkpoint holds (language.instruction: projected), one token (B, 1, P) of the pooled (B, E)."""
    if projection is None:
        return tokens, mask
    return torch.as_tensor(projection(pooled))[:, None], torch.ones(len(pooled), 1, dtype=torch.bool)
