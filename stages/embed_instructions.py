"""Stage embed_instructions: every skill's phrasings through the frozen sentence encoder → data/language/instructions.npz.

The phrasings are the env's (`EnvSpec.instructions`: PlayTable's are diwa.language.instructions).

The arrays: tokens (N, L, E) zero-padded token embeddings, mask (N, L), pooled (N, E) normalised
mean-pooled embeddings, skill (N,) and split (N,) names ("train" or "heldout"), text (N,). No other
stage loads the encoder. The metrics say how close the encoder puts different skills' phrasings
(cosine of pooled embeddings), which is why the planner learns its own projection of the tokens.
"""
from __future__ import annotations

import time
from typing import Sequence

import numpy as np

from diwa import paths
from diwa.atomic_files import replaced_atomically
from diwa.config import load_stage_params
from diwa.envs import get_env_spec
from diwa.errors import ConfigError
from diwa.language.encoder import embed, load_encoder
from diwa.language.instructions import all_instructions
from diwa.tracking import stage_run
from stages.common import parse_args, repo_root, run_main, write_json


def _cosines(pooled: np.ndarray, skills: np.ndarray) -> dict[str, float]:
    """Mean cosine of pooled embeddings within a skill and across skills, and the closest pair of skills."""
    sim = pooled @ pooled.T  # (N, N), rows are unit vectors
    same = skills[:, None] == skills[None]
    off = ~np.eye(len(skills), dtype=bool)
    names = sorted(set(skills.tolist()))
    means = np.array([[sim[np.ix_(skills == a, skills == b)].mean() for b in names] for a in names])
    np.fill_diagonal(means, -np.inf)
    i, j = np.unravel_index(np.argmax(means), means.shape)
    return {"cosine_same_skill": float(sim[same & off].mean()), "cosine_other_skill": float(sim[~same].mean()),
            "closest_skills": f"{names[i]} / {names[j]}", "closest_skills_cosine": float(means[i, j])}


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    params = load_stage_params(args.params, ["env", "demos", "language", "tracking"], args.overrides)
    skills = params.language.skills or params.demos.skills
    root = repo_root()
    spec = get_env_spec(params.env.name)
    missing = [s for s in skills if s not in spec.instructions]
    if missing:
        raise ConfigError(f"language.skills: env {spec.name!r} gives no instructions for {', '.join(missing)} "
                          "(EnvSpec.instructions: skill -> {'train': phrasings, 'heldout': phrasings})")
    rows = [(skill, split, text) for split in ("train", "heldout")
            for skill, text in all_instructions(skills, split, spec.instructions)]
    section = {"language": {"encoder": params.language.encoder, "skills": skills}}
    with stage_run("embed_instructions", repo_root=root, cfg=params.tracking, params=section) as run:
        start = time.perf_counter()
        encoder = load_encoder(params.language.encoder)
        emb = embed(encoder, [text for _, _, text in rows])
        seconds = time.perf_counter() - start
        skill_col = np.array([s for s, _, _ in rows])
        arrays = {"tokens": emb.tokens, "mask": emb.mask, "pooled": emb.pooled, "skill": skill_col,
                  "split": np.array([s for _, s, _ in rows]), "text": np.array([t for _, _, t in rows])}
        with replaced_atomically(root / paths.INSTRUCTIONS) as tmp, open(tmp, "wb") as f:
            np.savez(f, **arrays)  # a file object: np.savez would append .npz to the temporary's name
        metrics = {"instructions": len(rows), "skills": len(skills), "max_tokens": int(emb.tokens.shape[1]),
                   "embedding_dim": int(emb.tokens.shape[2]), "seconds": round(seconds, 2),
                   **_cosines(emb.pooled, skill_col)}
        write_json(root / paths.metrics("language/instructions"), metrics)
        run.log_metrics({k: v for k, v in metrics.items() if isinstance(v, (int, float))})


if __name__ == "__main__":
    run_main(main)
