"""The fidelity gate pooled over skills: what the `gate` stage reads from every skill's diagnose JSON.

Plain dictionaries and numpy only (no torch), so the stage that pools them starts in a fraction of a second.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np


def pooled(skills: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The gate over skills (skill -> its diagnose JSON): means of the rates, sums of the pair counts."""
    def mean(path: tuple[str, ...]) -> float | None:
        values = [_get(s, path) for s in skills.values()]
        values = [v for v in values if v is not None]
        return float(np.mean(values)) if values else None

    keys = {"replay_given_real_success": ("replay", "given_real_success"),
            "replay_given_real_failure": ("replay", "given_real_failure"),
            "imagined_given_real_success": ("imagined", "given_real_success"),
            "imagined_given_real_failure": ("imagined", "given_real_failure"),
            "ee_error_free_cm": ("chunks", "ee_error_free_cm"),
            "ee_error_contact_cm": ("chunks", "ee_error_contact_cm"),
            "event_recall": ("chunks", "event_recall"),
            "event_precision": ("chunks", "event_precision"),
            "false_events_per_100_chunks": ("chunks", "false_events_per_100_chunks"),
            "base_real_success": ("real", "success_rate")}
    out: dict[str, Any] = {name: mean(path) for name, path in keys.items()}
    out["pairs"] = sum(s["ordering"]["pairs"] for s in skills.values())
    out["pairs_agree"] = sum(s["ordering"]["pairs_agree"] for s in skills.values())
    out["picks_real_best"] = sum(s["ordering"]["pick_is_real_best"] for s in skills.values())
    out["skills"] = len(skills)
    return out


def _get(d: Mapping[str, Any], path: tuple[str, ...]) -> Any:
    for key in path:
        if not isinstance(d, Mapping) or key not in d:
            return None
        d = d[key]
    return d
