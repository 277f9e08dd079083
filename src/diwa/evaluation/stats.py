"""Success statistics: Wilson and Newcombe intervals, and how well imagination predicts real success."""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval (default 95%) of `successes` out of `trials`."""
    if trials <= 0:
        raise ValueError("trials must be positive")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in [0, {trials}], got {successes}")
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def success_summary(successes: list[bool], lengths: list[int]) -> dict[str, float | int]:
    """Success rate with its 95% Wilson interval, and episode-length statistics."""
    n, k = len(successes), int(sum(successes))
    low, high = wilson_interval(k, n)
    won = [length for length, s in zip(lengths, successes) if s]
    return {"success_rate": k / n, "ci_low": low, "ci_high": high, "episodes": n, "successes": k,
            "mean_length": float(sum(lengths) / n),
            "mean_success_length": float(sum(won) / len(won)) if won else float("nan")}


def difference_interval(k_base: int, n_base: int, k_new: int, n_new: int, z: float = 1.96) -> tuple[float, float]:
    """95% interval of p_new - p_base by Newcombe's hybrid score method (from the two Wilson intervals)."""
    p1, p2 = k_base / n_base, k_new / n_new
    l1, u1 = wilson_interval(k_base, n_base, z)
    l2, u2 = wilson_interval(k_new, n_new, z)
    diff = p2 - p1
    low = diff - math.sqrt((p2 - l2) ** 2 + (u1 - p1) ** 2)
    high = diff + math.sqrt((u2 - p2) ** 2 + (p1 - l1) ** 2)
    return max(-1.0, low), min(1.0, high)


def imagination_calibration(real: Sequence[bool], imagined: np.ndarray) -> dict[str, float | None]:
    """How well imagined outcomes (R, N) from N real starts predict the N real outcomes of the same policy.

    A faithful world model gives imagined ≈ real success rates, and a high imagined rate exactly on
    the starts that succeed for real: `given_real_success` well above `given_real_failure`, and a
    positive correlation between the per-start imagined rate and the real outcome. None where undefined.
    """
    outcome = np.asarray(real, dtype=bool)  # (N,)
    imagined = np.asarray(imagined, dtype=float)  # (R, N)
    if imagined.ndim != 2 or imagined.shape[1] != len(outcome):
        raise ValueError(f"imagined must be (repeats, {len(outcome)}), got {imagined.shape}")
    per_start = imagined.mean(0)  # (N,)

    def mean_or_none(x: np.ndarray) -> float | None:
        return float(x.mean()) if len(x) else None

    varies = outcome.std() > 0 and per_start.std() > 0
    return {"imagined_success_rate": float(per_start.mean()), "real_success_rate": float(outcome.mean()),
            "given_real_success": mean_or_none(per_start[outcome]),
            "given_real_failure": mean_or_none(per_start[~outcome]),
            "correlation": float(np.corrcoef(per_start, outcome.astype(float))[0, 1]) if varies else None,
            "repeats": int(imagined.shape[0])}
