"""Evaluation of policies in the real simulator: rollouts through the world-model filter, success statistics.

The names load on first use (PEP 562): `from diwa.evaluation import wilson_interval` reads stats.py alone, so the
stages that only pool metrics (report, gate) start without importing torch.
"""
from __future__ import annotations

from importlib import import_module
from typing import Any

_WHERE = {"EvalResult": "rollout", "evaluate_from_starts": "rollout", "evaluate_policy": "rollout",
          "difference_interval": "stats", "imagination_calibration": "stats", "success_summary": "stats",
          "wilson_interval": "stats"}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(f"{__name__}.{_WHERE[name]}"), name)
