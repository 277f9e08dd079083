"""Which strategy an episode followed, and how well a policy covers the modes of its demonstrations.

PlayTable's scripted experts (diwa.envs.experts) draw one of two strategies per episode. Each
skill's strategies differ in one or two interpretable quantities, read from the observations alone
('proprio': ee xyz, palm roll/pitch/yaw, finger opening, gripper command; 'scene': joint positions,
see diwa.envs.layout): where the ee touches the fixture at contact (the first frame the skill's joint
has moved), the palm's yaw at contact, or the height at which the ee closes in on the button. Values
inside one strategy's box are that strategy; values in none fit neither ("between"). The rules are
fixed from the experts' geometry, not fitted to data.
"""
from __future__ import annotations

import functools
from collections import Counter
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from diwa.envs.layout import SCENE_INDEX

BETWEEN = "between"
CONTACT_MOVE = 0.005  # joint travel (m) from the start, in the skill's direction, that marks contact
BUTTON_RADIUS = 0.03  # horizontal distance (m) from the cap's axis within which the ee is "over the button"
EE, YAW = slice(0, 3), 5  # proprio entries: ee xyz, palm yaw

Feature = Callable[[np.ndarray, np.ndarray], float | None]  # (proprio (T, P), scene (T, S)) -> value


@functools.cache
def _fixtures() -> dict[str, tuple[str, np.ndarray, np.ndarray]]:
    """Per fixture geom: its joint, its world position at joint 0 (3,) and the joint's world axis (3,)."""
    import mujoco

    from diwa.envs.playtable import load_model

    model = load_model()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)  # qpos0: every slide joint at 0
    out = {}
    for geom, joint in (("drawer_handle", "drawer"), ("drawer_front", "drawer"), ("slider_handle", "slider"),
                        ("switch_knob", "switch"), ("button_cap", "button")):
        j = model.joint(joint).id
        body = model.jnt_bodyid[j]
        axis = data.xmat[body].reshape(3, 3) @ model.jnt_axis[j]
        out[geom] = (joint, data.geom_xpos[model.geom(geom).id].copy(), axis)
    return out


def fixture_track(geom: str, scene: np.ndarray) -> np.ndarray:
    """World position of a fixture geom (drawer_handle, drawer_front, slider_handle, switch_knob, button_cap)
    in every frame of `scene` (T, S) -> (T, 3)."""
    joint, origin, axis = _fixtures()[geom]
    return origin + scene[:, SCENE_INDEX[joint], None] * axis  # (T, 3)


def contact_frame(scene: np.ndarray, joint: str, sign: float) -> int | None:
    """First frame at which `joint` has moved CONTACT_MOVE from its start in direction `sign`; None if never."""
    q = scene[:, SCENE_INDEX[joint]]  # (T,)
    moved = np.flatnonzero(sign * (q - q[0]) > CONTACT_MOVE)
    return int(moved[0]) if len(moved) else None


def offset_at_contact(joint: str, sign: float, geom: str, axis: int, scale: float = 1.0,
                      absolute: bool = False) -> Feature:
    """Feature: `scale` * (ee - fixture) along world `axis` (0 x, 1 y, 2 z) at the contact frame (its size if
    `absolute`)."""
    def feature(proprio: np.ndarray, scene: np.ndarray) -> float | None:
        t = contact_frame(scene, joint, sign)
        if t is None:
            return None
        offset = float(scale * (proprio[t, axis] - fixture_track(geom, scene[t: t + 1])[0, axis]))
        return abs(offset) if absolute else offset

    return feature


def yaw_at_contact(joint: str, sign: float) -> Feature:
    """Feature: the palm's yaw at contact folded to [0, pi/2] (a parallel gripper is the same turned by pi)."""
    def feature(proprio: np.ndarray, scene: np.ndarray) -> float | None:
        t = contact_frame(scene, joint, sign)
        if t is None:
            return None
        yaw = np.mod(proprio[t, YAW], np.pi)
        return float(min(yaw, np.pi - yaw))

    return feature


def button_entry_height(proprio: np.ndarray, scene: np.ndarray) -> float | None:
    """Feature: ee height at the last frame before the press at which it came within BUTTON_RADIUS of the cap's
    axis (from above: high; from the side: low); the start height when it never left that radius."""
    t = contact_frame(scene, "button", -1.0)
    if t is None:
        return None
    ee = proprio[: t + 1, EE]  # (t+1, 3)
    cap = fixture_track("button_cap", scene[: t + 1])  # (t+1, 3)
    outside = np.flatnonzero(np.linalg.norm(ee[:, :2] - cap[:, :2], axis=1) >= BUTTON_RADIUS)
    entry = 0 if len(outside) == 0 else min(int(outside[-1]) + 1, t)
    return float(ee[entry, 2])


Band = tuple[float, float]  # [low, high], inclusive; -inf / inf for an open end
INF = float("inf")


@dataclass(frozen=True)
class ModeRule:
    """A skill's strategies as disjoint boxes over a few scalar features: an episode is the strategy whose box holds
    its features, BETWEEN where none does (or there was no contact)."""

    features: tuple[Feature, ...]
    boxes: dict[str, tuple[Band, ...]]  # strategy -> one band per feature

    @property
    def modes(self) -> tuple[str, ...]:
        """The strategy names."""
        return tuple(self.boxes)

    def label(self, values: Sequence[float | None]) -> str:
        """The strategy whose box holds `values` (one per feature), else BETWEEN."""
        if any(v is None or not np.isfinite(v) for v in values):
            return BETWEEN
        for mode, box in self.boxes.items():
            if all(low <= v <= high for v, (low, high) in zip(values, box)):
                return mode
        return BETWEEN


# The bands follow how diwa.envs.experts builds each strategy and the fixtures' geometry (drawer and slider bars:
# capsules of radius 0.008; closed fingertips reach 0.014 either side of the ee). The ranges quoted are what 40 expert
# episodes per skill showed (noise 0.1; design seeds episode_rng(9000, "modes-design/<skill>", i), apart from every
# evaluation, validation and test start).
def _slider(direction: float) -> ModeRule:
    # dir * (ee x - bar centre x) at contact: push_end pushes the bar's trailing end (at -0.04) from outside
    # (-0.058..-0.047), grasp_drag grasps the bar between its centre and the leading post (+0.016..+0.027)
    return ModeRule((offset_at_contact("slider", direction, "slider_handle", 0, direction),),
                    {"push_end": ((-0.07, -0.04),), "grasp_drag": ((0.008, 0.04),)})


def _switch(direction: float) -> ModeRule:
    # palm yaw at contact, folded: push_face keeps the palm square (0.000..0.006), grasp_across turns the fingers
    # across the knob (1.565..1.571, i.e. pi/2)
    return ModeRule((yaw_at_contact("switch", direction),),
                    {"push_face": ((0.0, 0.4),), "grasp_across": ((1.1, INF),)})


# button: the ee's height where it closes in on the cap: low when it comes in from a side (0.058..0.072), from above
# at 0.121..0.167
_BUTTON = ModeRule((button_entry_height,), {"from_side": ((-INF, 0.085),), "from_above": ((0.1, INF),)})

RULES: dict[str, ModeRule] = {
    # ee y - bar y at contact: grasp holds the bar between the fingers (-0.015..-0.008); hook pulls with closed
    # fingers behind the bar (+0.017..+0.023), in front of the front panel (+0.05)
    "open_drawer": ModeRule((offset_at_contact("drawer", 1.0, "drawer_handle", 1),),
                            {"grasp": ((-0.03, 0.0),), "hook": ((0.01, 0.045),)}),
    # ee y - front panel y and |ee x - panel centre x| at contact: push_handle pushes the bar, 0.055 in front of
    # the panel (y -0.076..-0.066, |x| 0.001..0.040) within its span (|x| < 0.06); push_panel pushes the panel
    # beside the bar (y -0.024..-0.016, |x| 0.069..0.092), not through or over the bar
    "close_drawer": ModeRule((offset_at_contact("drawer", -1.0, "drawer_front", 1),
                              offset_at_contact("drawer", -1.0, "drawer_front", 0, absolute=True)),
                             {"push_handle": ((-INF, -0.058), (0.0, 0.055)),
                              "push_panel": ((-0.038, INF), (0.065, INF))}),
    "move_slider_left": _slider(-1.0),
    "move_slider_right": _slider(1.0),
    "turn_on_lightbulb": _switch(1.0),
    "turn_off_lightbulb": _switch(-1.0),
    "turn_on_led": _BUTTON,
    "turn_off_led": _BUTTON,
}


def mode_features(skill: str, obs: dict[str, np.ndarray]) -> tuple[float | None, ...]:
    """The skill's rule features of one episode's observations (key -> (T, d)); None where there was no contact."""
    proprio, scene = np.asarray(obs["proprio"]), np.asarray(obs["scene"])  # (T, P), (T, S)
    return tuple(feature(proprio, scene) for feature in RULES[skill].features)


def recognise_mode(skill: str, obs: dict[str, np.ndarray]) -> str:
    """The strategy one episode of `skill` followed (its obs: 'proprio' (T, P), 'scene' (T, S)), or BETWEEN."""
    return RULES[skill].label(mode_features(skill, obs))


def recogniser_accuracy(skill: str, episodes_obs: Sequence[dict[str, np.ndarray]],
                        labels: Sequence[str]) -> float | None:
    """Share of labelled episodes the rule labels correctly; None without episodes. The rules are fixed from
    the experts' geometry, not fitted, so every labelled episode is held out."""
    if not episodes_obs:
        return None
    if len(episodes_obs) != len(labels):
        raise ValueError(f"{len(episodes_obs)} episodes but {len(labels)} labels")
    return float(np.mean([recognise_mode(skill, o) == y for o, y in zip(episodes_obs, labels)]))


def rollout_modes(skill: str, observations: Sequence[dict[str, np.ndarray]], successes: Sequence[bool]) -> list[str]:
    """The recognised strategy of every successful episode (its obs: key -> (T, d)), in episode order."""
    return [recognise_mode(skill, obs) for obs, ok in zip(observations, successes) if ok]


def mode_coverage(modes: Sequence[str], rollout_modes: Sequence[str], demo_labels: Sequence[str | None],
                  accuracy: float | None) -> dict:
    """Each mode's share in the demos (over the labelled ones) and among the successful rollouts' recognised
    modes, the rollouts' share of BETWEEN, their counts and the recogniser's held-out accuracy; None where a
    share has no episodes."""
    known = [y for y in demo_labels if y is not None]
    demos, rollouts = Counter(known), Counter(rollout_modes)
    n = len(rollout_modes)

    def share(count: int, total: int) -> float | None:
        return count / total if total else None

    return {
        "modes": list(modes),
        "demo_share": {m: share(demos[m], len(known)) for m in modes},
        "rollout_share": {m: share(rollouts[m], n) for m in modes},
        "between": share(rollouts[BETWEEN], n),
        "rollout_counts": {m: rollouts[m] for m in (*modes, BETWEEN)},
        "rollouts": n,
        "demos_labelled": len(known),
        "accuracy": accuracy,
    }
