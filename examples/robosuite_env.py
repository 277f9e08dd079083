"""robosuite's Lift (a Panda, a cube, OSC_POSE delta actions) as a diwa env: `env.name: robosuite_env:register`.

robosuite 1.5 needs MuJoCo 3.x, so it lives in its own venv beside diwa (MuJoCo is diwa's `playtable` extra):
  python -m venv rs && rs/bin/pip install torch robosuite==1.5.2 mujoco==3.3.0 && rs/bin/pip install -e . --no-deps
  (plus diwa's other dependencies), then `PYTHONPATH=examples rs/bin/diwa check-env robosuite_env:register`.
Observations: proprio = eef xyz, eef quat, finger qpos (9); object = cube xyz, cube quat, gripper-to-cube (10).
The oracle reads `object` (cube z above the table by 4 cm), robosuite's own `_check_success` is info["success"]:
check-env compares the two. env.options: control_freq (Hz), offscreen (a renderer for agentview images/strips).
Play (play.agent_options: pick_prob) mixes noisy, cut-off pick attempts with random drifts, so that the world model
sees the cube grasped and lifted. The language stages read INSTRUCTIONS. The whole DAG: examples/robosuite_params.yaml.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from diwa.envs import EnvSpec

TABLE_TOP = 0.8  # Lift's table_offset z
LIFTED = 0.04  # robosuite's margin: the cube counts as lifted this far above the table top
STATE = mujoco.mjtState.mjSTATE_INTEGRATION
GRIP = 2  # the Panda gripper's integrated command: robosuite resets it to zeros(1), a step makes it (2,)
OBS = {"proprio": ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"),
       "object": ("cube_pos", "cube_quat", "gripper_to_cube_pos")}


class LiftOptions(BaseModel):
    """env.options of robosuite Lift."""

    model_config = ConfigDict(extra="forbid")
    control_freq: int = Field(20, ge=1, description="Policy steps per simulated second.")
    offscreen: bool = Field(False, description="Build an offscreen renderer (agentview images, evaluation strips).")


class RobosuiteLift(gym.Env):
    """Gymnasium view of robosuite Lift: dict observations, `reset(options={"skill"|"state"})`, exact state."""

    def __init__(self, obs_keys=("proprio", "object"), image_size: int = 64, skill: str | None = None,
                 control_freq: int = 20, offscreen: bool = False) -> None:
        import robosuite

        self.obs_keys, self.image_size, self.skill = tuple(obs_keys), image_size, skill
        self._env = robosuite.make("Lift", robots="Panda", has_renderer=False, use_camera_obs=False,
                                   has_offscreen_renderer=offscreen or "rgb_agentview" in self.obs_keys,
                                   control_freq=control_freq, ignore_done=True, hard_reset=False)
        spaces = {k: gym.spaces.Box(-np.inf, np.inf, (9 if k == "proprio" else 10,), np.float32)
                  for k in self.obs_keys if k in OBS}
        spaces.update({k: gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
                       for k in self.obs_keys if k not in OBS})
        self.observation_space = gym.spaces.Dict(spaces)
        low, high = self._env.action_spec
        self.action_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32))
        self.raw: dict[str, np.ndarray] = {}
        self._skill = skill

    def _observation(self, raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        self.raw = raw
        obs = {k: np.concatenate([raw[n] for n in OBS[k]]).astype(np.float32) for k in self.obs_keys if k in OBS}
        if "rgb_agentview" in self.obs_keys:
            obs["rgb_agentview"] = self.render_camera("agentview")
        return obs

    def _info(self) -> dict[str, Any]:
        return {"success": bool(self._env._check_success())} if self._skill else {}

    def get_state(self) -> np.ndarray:
        """MuJoCo's integration state (qpos, qvel, warm start, ctrl, ...), then the Panda gripper's integrated
        command (robosuite keeps it in Python: the fingers' next action depends on it; GRIP values), float64."""
        sim = self._env.sim
        state = np.empty(mujoco.mj_stateSize(sim.model._model, STATE))
        mujoco.mj_getState(sim.model._model, sim.data._data, state, STATE)
        return np.concatenate([state, np.broadcast_to(np.ravel(self._gripper.current_action), GRIP)])

    def set_state(self, state: np.ndarray) -> None:
        """Restore a get_state() vector in place (the episode's skill and start stay)."""
        sim, state = self._env.sim, np.asarray(state, np.float64)
        physics, grip = state[:-GRIP], state[-GRIP:]
        mujoco.mj_setState(sim.model._model, sim.data._data, physics, STATE)
        sim.forward()  # positions, contacts, sensors for the observations; it overwrites qacc_warmstart, so:
        mujoco.mj_setState(sim.model._model, sim.data._data, physics, STATE)  # the solver's warm start as saved
        self._gripper.current_action = grip.copy()
        self._env._update_observables(force=True)

    @property
    def _gripper(self) -> Any:
        return self._env.robots[0].gripper["right"]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """A random cube pose from self.np_random (robosuite's placement and robot noise draw from it)."""
        super().reset(seed=seed)
        options = options or {}
        self._skill = options.get("skill", self.skill)
        self._env.rng = self._env.placement_initializer.rng = self.np_random
        raw = self._env.reset()
        if "state" in options:
            self.set_state(options["state"])
            raw = self._env._get_observations(force_update=True)
        return self._observation(raw), self._info()

    def step(self, action: np.ndarray):
        self._env.step(np.clip(np.asarray(action, np.float64), -1.0, 1.0))
        self._env.sim.forward()  # robosuite leaves poses a substep behind; set_state cannot: so neither does step
        raw = self._env._get_observations(force_update=True)
        info = self._info()
        return self._observation(raw), float(info.get("success", False)), False, False, info

    def render_camera(self, camera: str) -> np.ndarray:
        """RGB (H, W, 3) uint8 from a robosuite camera (needs env.options.offscreen or an rgb_ key)."""
        if self._env.sim._render_context_offscreen is None:
            raise RuntimeError("robosuite Lift was built without an offscreen renderer: set env.options.offscreen")
        return self._env.sim.render(camera_name=camera, width=self.image_size, height=self.image_size)[::-1].copy()

    def close(self) -> None:
        self._env.close()


@dataclass(frozen=True)
class Lift:
    """The skill: the cube ends 4 cm above the table top (robosuite's rule, on the observed cube z)."""

    name: str = "lift"
    precondition: tuple = ()

    def success(self, start: np.ndarray, now: np.ndarray) -> bool:
        return bool(now[2] > TABLE_TOP + LIFTED)


class PickExpert:
    """Above the cube, down, close, up: OSC_POSE position deltas from the privileged cube and eef positions."""

    def __init__(self, rng: np.random.Generator, noise: float) -> None:
        self.rng, self.noise, self.closed_for = rng, noise, 0

    def act(self, env: gym.Env) -> np.ndarray:
        raw = env.unwrapped.raw
        eef, cube = raw["robot0_eef_pos"], raw["cube_pos"]
        offset = cube - eef
        a = np.zeros(7)
        if self.closed_for == 0 and (np.linalg.norm(offset[:2]) > 0.01 or offset[2] < -0.01):
            target = cube + np.array([0.0, 0.0, 0.08 if np.linalg.norm(offset[:2]) > 0.01 else 0.0])
            a[:3], a[6] = np.clip(10 * (target - eef), -1, 1), -1.0
        else:
            self.closed_for += 1  # grasp a few steps in place, then lift
            a[:3], a[6] = ([0, 0, 0] if self.closed_for < 8 else [0, 0, 1]), 1.0
        a[:6] += self.noise * self.rng.standard_normal(6)
        return np.clip(a, -1, 1)


class PlayOptions(BaseModel):
    """play.agent_options of robosuite Lift."""

    model_config = ConfigDict(extra="forbid")
    pick_prob: float = Field(0.5, ge=0, le=1, description="Share of play segments that are noisy pick attempts.")


class Play:
    """Play in segments: a noisy pick attempt (cut off wherever the segment ends) with probability pick_prob,
    else a drift in a random direction with noise, the gripper held open or closed."""

    def __init__(self, rng: np.random.Generator, noise: float, pick_prob: float = 0.5) -> None:
        self.rng, self.noise, self.pick_prob, self.left = rng, noise, pick_prob, 0

    def act(self, env: gym.Env) -> np.ndarray:
        if self.left == 0:
            pick = self.rng.random() < self.pick_prob
            self.left = int(self.rng.integers(30, 70) if pick else self.rng.integers(10, 30))
            self.pick = PickExpert(self.rng, max(self.noise, 0.2)) if pick else None
            self.drift = np.append(self.rng.uniform(-1, 1, 6) * [1, 1, 1, .2, .2, .2], self.rng.choice([-1.0, 1.0]))
        self.left -= 1
        if self.pick is not None:
            return self.pick.act(env)
        return np.clip(self.drift + np.append(self.noise * self.rng.standard_normal(6), 0), -1, 1)


INSTRUCTIONS = {"lift": {
    "train": ("lift the cube", "pick up the cube", "raise the red cube", "grasp the cube and lift it",
              "pick the block up", "lift the block off the table", "take the cube and raise it", "cube: lift it",
              "grab the cube and pull it up", "pick up the red block"),
    "heldout": ("could you please hoist the box", "the cube should be in the air", "I need the block held up high",
                "cube up, please", "get that little box off the tabletop")}}


def register() -> EnvSpec:
    """The EnvSpec of robosuite Lift for `env.name: robosuite_env:register`."""
    return EnvSpec(
        name="robosuite_lift", make_env=RobosuiteLift, skills={"lift": Lift()},
        make_expert=lambda skill, env, rng, noise: PickExpert(rng, noise),
        make_play_agent=lambda rng, noise, **options: Play(rng, noise, **options), play_options=PlayOptions,
        obs_shapes={"proprio": (9,), "object": (10,)}, images={"rgb_agentview": "agentview"},
        cameras=("agentview",), oracle_keys=("object",), tracked_objects={"cube": ("object", slice(0, 3))},
        env_options=LiftOptions, packages=("robosuite", "mujoco"), instructions=INSTRUCTIONS,
    )
