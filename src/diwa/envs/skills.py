"""The eight PlayTable skills: reset precondition, success oracle on scene deltas, scripted expert."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from diwa.envs.layout import SCENE_INDEX

DRAWER_DELTA = 0.08  # of a 0.16 m travel
SLIDER_DELTA = 0.10  # of a 0.24 m travel

Oracle = Callable[[np.ndarray, np.ndarray], bool]


def moved(variable: str, sign: float, threshold: float) -> Oracle:
    """Oracle: `variable` moved by at least `threshold` in direction `sign` since the start."""
    i = SCENE_INDEX[variable]

    def success(start: np.ndarray, now: np.ndarray) -> bool:
        return bool(sign * (now[..., i] - start[..., i]) >= threshold)

    return success


def switched(variable: str, to: float) -> Oracle:
    """Oracle: the binary `variable` was the opposite of `to` at the start and is `to` now."""
    i = SCENE_INDEX[variable]

    def success(start: np.ndarray, now: np.ndarray) -> bool:
        return bool(abs(start[..., i] - (1 - to)) < 0.5 and abs(now[..., i] - to) < 0.5)

    return success


@dataclass(frozen=True)
class Skill:
    """A skill: `precondition` overrides reset ranges of scene variables; `success(start, now)` is the oracle."""

    name: str
    precondition: dict[str, tuple[float, float]] = field(default_factory=dict)
    success: Oracle = lambda start, now: False


SKILLS: dict[str, Skill] = {
    s.name: s
    for s in (
        Skill("open_drawer", {"drawer": (0.0, 0.03)}, moved("drawer", +1, DRAWER_DELTA)),
        Skill("close_drawer", {"drawer": (0.12, 0.16)}, moved("drawer", -1, DRAWER_DELTA)),
        Skill("move_slider_left", {"slider": (0.0, 0.12)}, moved("slider", -1, SLIDER_DELTA)),
        Skill("move_slider_right", {"slider": (-0.12, 0.0)}, moved("slider", +1, SLIDER_DELTA)),
        Skill("turn_on_lightbulb", {"switch": (0.0, 0.02)}, switched("bulb", 1.0)),
        Skill("turn_off_lightbulb", {"switch": (0.06, 0.08)}, switched("bulb", 0.0)),
        Skill("turn_on_led", {"led": (0.0, 0.49)}, switched("led", 1.0)),
        Skill("turn_off_led", {"led": (0.5, 1.0)}, switched("led", 0.0)),
    )
}
