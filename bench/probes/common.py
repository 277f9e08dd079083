"""What the probes share: validation starts that never touch the evaluation ones, policy paths, number cells."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from diwa import paths


def validation_seeds(evaluate: Any, start_seed: int, episodes: int) -> list[int]:
    """Start seeds start_seed + i (i < episodes); exits with one line if they overlap the evaluate stage's starts."""
    first, last = evaluate.start_seed, evaluate.start_seed + evaluate.episodes - 1
    if start_seed <= last and start_seed + episodes - 1 >= first:
        raise SystemExit(f"--start-seed {start_seed}: overlaps the evaluation starts ({first}..{last})")
    return [start_seed + i for i in range(episodes)]


def policy_path(root: Path, name: str, skill: str, seed: int) -> Path:
    """A policy checkpoint: a name in data/policy/<skill>/seed<N>/ (base, finetuned, online) or a path with {skill}."""
    return Path(name.format(skill=skill)) if "{skill}" in name else root / paths.policy(skill, seed, name)


def cell(value: float | None, width: int = 6) -> str:
    """A rate right-aligned in `width` characters, '—' where undefined."""
    return f"{'—' if value is None else f'{value:.2f}':>{width}s}"
