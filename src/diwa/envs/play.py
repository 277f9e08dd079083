"""A task-agnostic play agent: random chains of skills, abandoned and fumbled attempts, block play, free motion."""
from __future__ import annotations

import dataclasses

import numpy as np

from diwa.envs.experts import CLOSED, OPEN, Phase, WaypointExpert, make_expert
from diwa.envs.layout import BLOCKS, SCENE_INDEX
from diwa.envs.playtable import PlayTableEnv

SEGMENT_WEIGHTS = {"skill": 0.86, "block": 0.08, "free": 0.06}
# Which scene variable moves when the play agent works on each object.
OBJECT_JOINT = {"drawer": "drawer", "slider": "slider", "switch": "switch", "led": "button"}
# Teleoperators move fast through free space and slow down in contact (fractions of the max speed).
APPROACH_SPEED, CONTACT_SPEED = (0.8, 1.0), (0.25, 0.6)
UNDO_PROB = 0.5  # after finishing a skill, chance of undoing it right away (open then close, on then off)


def skill_for(obj: str, scene: np.ndarray) -> str:
    """The skill on `obj` whose precondition holds in `scene`."""
    value = scene[SCENE_INDEX[obj]]
    if obj == "drawer":
        return "open_drawer" if value < 0.08 else "close_drawer"
    if obj == "slider":
        return "move_slider_left" if value > 0.0 else "move_slider_right"
    if obj == "switch":
        return "turn_on_lightbulb" if scene[SCENE_INDEX["bulb"]] < 0.5 else "turn_off_lightbulb"
    return "turn_on_led" if scene[SCENE_INDEX["led"]] < 0.5 else "turn_off_led"


def _block_expert(env: PlayTableEnv, rng: np.random.Generator, noise: float) -> WaypointExpert:
    """Push a block along the table, or pick it up and put it down elsewhere."""
    name = BLOCKS[rng.integers(len(BLOCKS))]
    b = env.object_positions()[name]
    ee = env.ee_position()
    goal = np.array([rng.uniform(-0.32, 0.06), rng.uniform(-0.2, 0.06)])
    if rng.random() < 0.5:
        direction = (goal - b[:2]) / (np.linalg.norm(goal - b[:2]) + 1e-6)
        start = b[:2] - 0.05 * direction
        phases = [Phase(np.array([ee[0], ee[1], max(ee[2], 0.12)]), CLOSED, 0.03),
                  Phase(np.array([*start, 0.12]), CLOSED, 0.02), Phase(np.array([*start, 0.025]), CLOSED, 0.01),
                  Phase(np.array([*goal, 0.025]), CLOSED, 0.015, 30), Phase(np.array([*goal, 0.12]), CLOSED, 0.02)]
    else:
        phases = [Phase(np.array([ee[0], ee[1], max(ee[2], 0.12)]), OPEN, 0.03),
                  Phase(np.array([b[0], b[1], 0.12]), OPEN, 0.015), Phase(np.array([b[0], b[1], 0.022]), OPEN, 0.008),
                  Phase(np.array([b[0], b[1], 0.022]), CLOSED, 1.0, 4, 4), Phase(np.array([b[0], b[1], 0.12]), CLOSED, 0.02),
                  Phase(np.array([*goal, 0.12]), CLOSED, 0.02), Phase(np.array([*goal, 0.03]), CLOSED, 0.01),
                  Phase(np.array([*goal, 0.03]), OPEN, 1.0, 3, 3), Phase(np.array([*goal, 0.12]), OPEN, 0.02)]
    return WaypointExpert(phases, yaw=rng.uniform(-0.5, 0.5), speed=rng.uniform(0.5, 1.0), noise=noise, rng=rng)


def _free_expert(env: PlayTableEnv, rng: np.random.Generator, noise: float) -> WaypointExpert:
    """Wander through a few random points above the table with random gripper use."""
    phases = [Phase(rng.uniform([-0.3, -0.22, 0.08], [0.3, 0.05, 0.3]), float(rng.choice([OPEN, CLOSED])), 0.02, 25)
              for _ in range(rng.integers(1, 3))]
    return WaypointExpert(phases, yaw=rng.uniform(-0.6, 0.6), speed=rng.uniform(0.3, 1.0), noise=noise, rng=rng)


def _offset_phases(phases: list[Phase], rng: np.random.Generator, offset: tuple[float, float]) -> list[Phase]:
    """The same phases with every target moved by one random vector of length in `offset` (m)."""
    direction = rng.standard_normal(3)
    shift = direction / np.linalg.norm(direction) * rng.uniform(*offset)
    return [dataclasses.replace(p, target=p.target + shift) for p in phases]


class PlayAgent:
    """Chains segments (skill attempts, some abandoned midway; block play; free motion) forever.

    Its keyword settings are params play.agent_options, checked when params load by
    diwa.envs.registry.PlayAgentOptions (the same names, bounds and defaults).
    """

    def __init__(self, rng: np.random.Generator, noise: float = 0.1, abandon_prob: float = 0.2,
                 fumble_prob: float = 0.0, fumble_offset: tuple[float, float] = (0.02, 0.06),
                 tilt_prob: float = 0.0, tilt_max: float = 0.6, jitter_prob: float = 0.0, jitter_std: float = 0.3):
        probs = {"abandon_prob": abandon_prob, "fumble_prob": fumble_prob, "tilt_prob": tilt_prob,
                 "jitter_prob": jitter_prob}
        bad = {k: v for k, v in probs.items() if not 0.0 <= v <= 1.0}
        if bad:
            raise ValueError(f"probabilities must be in [0, 1], got {bad}")
        if jitter_std < 0 or tilt_max < 0:
            raise ValueError(f"jitter_std and tilt_max must be >= 0, got {jitter_std} and {tilt_max}")
        if len(fumble_offset) != 2 or not 0 <= fumble_offset[0] <= fumble_offset[1]:
            raise ValueError(f"fumble_offset must be [low, high] with 0 <= low <= high, got {list(fumble_offset)}")
        self.rng, self.noise, self.abandon_prob = rng, noise, abandon_prob
        # A fumbled attempt aims every waypoint a few cm off (a random direction): near misses, grasps of air,
        # shallow presses. The world model learns from them that getting close is not the same as succeeding.
        self.fumble_prob, self.fumble_offset = fumble_prob, tuple(fumble_offset)
        # A tilted segment holds the palm at a random roll and pitch (up to tilt_max rad) instead of level: play
        # then covers the tilted grippers a learned policy drifts into, and what they do to grasps and presses.
        self.tilt_prob, self.tilt_max = tilt_prob, tilt_max
        # A jittered segment adds N(0, jitter_std^2) to every action dimension, rotation and gripper included:
        # the shaky, half-released attempts a noisy learned policy makes, and what they do to the task.
        self.jitter_prob, self.jitter_std, self.jitter = jitter_prob, jitter_std, 0.0
        self.current: WaypointExpert | None = None
        self.budget = 0
        self.segments: list[str] = []
        self.moved_frames = dict.fromkeys(OBJECT_JOINT, 0)
        self._last_scene: np.ndarray | None = None
        self._finished_object: str | None = None  # object of the last skill segment that was not abandoned

    def begin_episode(self, rng: np.random.Generator) -> None:
        """Start a new episode with its own RNG; coverage counts carry over (one operator, one session)."""
        self.rng, self.current, self.budget = rng, None, 0
        self._last_scene, self._finished_object = None, None

    def _pick_object(self) -> str:
        """The object that has moved least so far (coverage, as instructed operators give)."""
        return min(OBJECT_JOINT, key=lambda o: (self.moved_frames[o], self.rng.random()))

    def _next_segment(self, env: PlayTableEnv) -> None:
        rng = self.rng
        kind = rng.choice(list(SEGMENT_WEIGHTS), p=list(SEGMENT_WEIGHTS.values()))
        undo = self._finished_object if rng.random() < UNDO_PROB else None
        self._finished_object = None
        if undo is not None or kind == "skill":
            obj = undo or self._pick_object()
            skill = skill_for(obj, env.scene_state())
            self.current = make_expert(skill, env, rng, self.noise, CONTACT_SPEED, APPROACH_SPEED)
            abandoned = rng.random() < self.abandon_prob
            fumbled = not abandoned and self.fumble_prob > 0 and rng.random() < self.fumble_prob  # no draw at 0
            if fumbled:
                self.current.phases = _offset_phases(self.current.phases, rng, self.fumble_offset)
            self._finished_object = None if abandoned or fumbled else obj
            self.budget = int(rng.integers(5, 25)) if abandoned else 90
            tag = " (abandoned)" if abandoned else " (fumbled)" if fumbled else ""
            self.segments.append(skill + tag)
        elif kind == "block":
            self.current, self.budget = _block_expert(env, rng, self.noise), 80
            self.segments.append("block")
        else:
            self.current, self.budget = _free_expert(env, rng, self.noise), 60
            self.segments.append("free")
        if self.tilt_prob > 0 and rng.random() < self.tilt_prob:  # no draw at 0: the same play as without tilts
            self.current.tilt = tuple(rng.uniform(-self.tilt_max, self.tilt_max, 2))
            self.segments[-1] += " (tilted)"
        self.jitter = 0.0
        if self.jitter_prob > 0 and rng.random() < self.jitter_prob:  # no draw at 0
            self.jitter = self.jitter_std
            self.segments[-1] += " (jittered)"

    def act(self, env: PlayTableEnv) -> np.ndarray:
        """Next action; starts a new segment when the current one is done or out of budget."""
        scene = env.scene_state()
        if self._last_scene is not None:
            for obj, joint in OBJECT_JOINT.items():
                i = SCENE_INDEX[joint]
                self.moved_frames[obj] += int(abs(scene[i] - self._last_scene[i]) > 2e-4)
        self._last_scene = scene
        if self.current is None or self.current.done or self.budget <= 0:
            self._next_segment(env)
        self.budget -= 1
        action = self.current.act(env)
        if self.jitter > 0:
            action = np.clip(action + self.jitter * self.rng.standard_normal(action.shape), -1.0, 1.0)
        return action
