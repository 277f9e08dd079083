"""PlayTable: a MuJoCo tabletop with a drawer, a sliding door, a button + LED, a switch + lightbulb
and three blocks, driven by a floating parallel gripper with 7-D relative end-effector actions."""
from __future__ import annotations

import atexit
from importlib import resources
from typing import Any

import gymnasium as gym
import numpy as np

from diwa.envs.layout import BLOCKS, BLOCKS_DIM, JOINTS, PROPRIO_DIM, SCENE_DIM, SCENE_INDEX  # noqa: F401  re-exported
from diwa.envs.mujoco_pin import require_mujoco
from diwa.envs.skills import SKILLS

mujoco = require_mujoco()  # the pinned version, or a ConfigError saying how to install it

ASSET = "playtable.xml"
OBS_KEYS = ("proprio", "scene", "blocks", "rgb_static", "rgb_gripper")

MAX_TRANSLATION = 0.02  # metres per env step at |action| = 1
MAX_ROTATION = 0.1      # radians per env step at |action| = 1
PALM_LOW = np.array([-0.42, -0.30, 0.09])
PALM_HIGH = np.array([0.42, 0.30, 0.45])
ROLL_PITCH_LIMIT = 0.6
FINGER_OPEN = 0.03

# Logic state kept in mjData.userdata, so it is part of the MuJoCo state (exact replay).
LED, BULB, BUTTON_LATCHED = 0, 1, 2
BUTTON_PRESSED_BELOW, BUTTON_RELEASED_ABOVE = -0.013, -0.006
SWITCH_ON_ABOVE, SWITCH_OFF_BELOW = 0.05, 0.03

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION

LED_RGBA = (np.array([0.2, 0.3, 0.2, 1.0]), np.array([0.2, 1.0, 0.2, 1.0]))
BULB_RGBA = (np.array([0.3, 0.3, 0.25, 1.0]), np.array([1.0, 0.95, 0.4, 1.0]))


# Uniform ranges of the scene variables at reset; a skill's precondition overrides some of them.
SCENE_RANGES: dict[str, tuple[float, float]] = {
    "drawer": (0.0, 0.16), "slider": (-0.12, 0.12), "button": (0.0, 0.0), "switch": (0.0, 0.08), "led": (0.0, 1.0),
}
BUTTON_XY = np.array([-0.25, -0.05])


def sample_block_poses(rng: np.random.Generator, n: int = len(BLOCKS)) -> list[tuple[float, float, float]]:
    """Non-overlapping (x, y, yaw) for the blocks in the free front-left area, clear of the button."""
    poses: list[tuple[float, float, float]] = []
    while len(poses) < n:
        x, y = rng.uniform(-0.34, 0.08), rng.uniform(-0.22, 0.08)
        if np.hypot(x - BUTTON_XY[0], y - BUTTON_XY[1]) < 0.08 or np.hypot(x + 0.16, y + 0.05) < 0.04:
            continue
        if all(np.hypot(x - px, y - py) > 0.07 for px, py, _ in poses):
            poses.append((x, y, rng.uniform(-np.pi / 4, np.pi / 4)))
    return poses


def load_model() -> mujoco.MjModel:
    """Compile the PlayTable MJCF shipped inside the package."""
    xml = resources.files("diwa.envs").joinpath("assets", ASSET).read_text()
    return mujoco.MjModel.from_xml_string(xml)


def euler_to_quat(rpy: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, cp, cy = np.cos(np.asarray(rpy) / 2)
    sr, sp, sy = np.sin(np.asarray(rpy) / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) of a quaternion (w, x, y, z), inverse of `euler_to_quat`."""
    w, x, y, z = q
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


class PlayTableEnv(gym.Env):
    """Gymnasium env of the PlayTable scene; `reset(options={"skill": name})` meets a skill's precondition."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(
        self,
        obs_keys: tuple[str, ...] | list[str] = ("proprio", "scene", "blocks"),
        image_size: int = 64,
        frame_skip: int = 20,
        skill: str | None = None,
        max_episode_steps: int | None = None,
        terminate_on_success: bool = False,
        render_mode: str | None = None,
    ) -> None:
        unknown = [k for k in obs_keys if k not in OBS_KEYS]
        if unknown:
            raise ValueError(f"unknown observation keys {unknown}; allowed: {OBS_KEYS}")
        self.obs_keys = tuple(obs_keys)
        self.image_size = image_size
        self.frame_skip = frame_skip
        self.skill = skill
        self.max_episode_steps = max_episode_steps
        self.terminate_on_success = terminate_on_success
        self.render_mode = render_mode
        self.model = load_model()
        self.data = mujoco.MjData(self.model)
        self._ids = self._lookup_ids()
        self._renderer: mujoco.Renderer | None = None
        self._state_size = mujoco.mj_stateSize(self.model, STATE_SPEC)
        self._gripper_cmd = 1.0
        self._start_scene = np.zeros(SCENE_DIM)
        self._steps = 0
        self._episode_skill = skill

        spaces: dict[str, gym.Space] = {}
        for key in self.obs_keys:
            if key == "proprio":
                spaces[key] = gym.spaces.Box(-np.inf, np.inf, (PROPRIO_DIM,), np.float32)
            elif key == "scene":
                spaces[key] = gym.spaces.Box(-np.inf, np.inf, (SCENE_DIM,), np.float32)
            elif key == "blocks":
                spaces[key] = gym.spaces.Box(-np.inf, np.inf, (BLOCKS_DIM,), np.float32)
            else:
                spaces[key] = gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)

    # ----------------------------------------------------------------------------- ids, state
    def _lookup_ids(self) -> dict[str, Any]:
        m = self.model
        jid = {name: m.joint(name).id for name in JOINTS + BLOCKS + ("gripper", "finger_left", "finger_right")}
        return {
            "qpos": {name: int(m.jnt_qposadr[j]) for name, j in jid.items()},
            "dof": {name: int(m.jnt_dofadr[j]) for name, j in jid.items()},
            "gripper_body": m.body("gripper").id,
            "ee_site": m.site("ee").id,
            "led_geom": m.geom("led").id,
            "bulb_geom": m.geom("lightbulb").id,
            "geoms": {name: m.geom(name).id for name in ("drawer_handle", "slider_handle", "switch_knob",
                                                          "button_cap", "drawer_front", "slider_door")},
        }

    @property
    def state_size(self) -> int:
        """Length of the flat MuJoCo state vector (qpos, qvel, ctrl, mocap, userdata, ...)."""
        return self._state_size

    def get_state(self) -> np.ndarray:
        """Full simulator state (float64), enough to replay an episode exactly."""
        state = np.empty(self._state_size)
        mujoco.mj_getState(self.model, self.data, state, STATE_SPEC)
        return state

    def set_state(self, state: np.ndarray) -> None:
        """Restore a state from `get_state`."""
        mujoco.mj_setState(self.model, self.data, np.asarray(state, dtype=np.float64), STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)
        self._gripper_cmd = 1.0 if self.data.ctrl[0] > FINGER_OPEN / 2 else -1.0

    # ----------------------------------------------------------------------------- observations
    def scene_state(self) -> np.ndarray:
        """Scene vector (see SCENE_INDEX): articulated joint positions and lights."""  # (SCENE_DIM,)
        q, adr = self.data.qpos, self._ids["qpos"]
        return np.array([*(q[adr[name]] for name in JOINTS), self.data.userdata[LED], self.data.userdata[BULB]])

    def blocks_state(self) -> np.ndarray:
        """Block poses: per block position (3) and quaternion (w, x, y, z)."""  # (BLOCKS_DIM,)
        q, adr = self.data.qpos, self._ids["qpos"]
        return np.concatenate([q[adr[name]: adr[name] + 7] for name in BLOCKS])

    def ee_position(self) -> np.ndarray:
        """Position of the point between the fingertips."""  # (3,)
        return self.data.site_xpos[self._ids["ee_site"]].copy()

    def proprio(self) -> np.ndarray:
        """Proprioception: ee position, palm orientation, finger opening, gripper command."""  # (8,)
        gid = self._ids["gripper_body"]
        q = self.data.qpos
        width = q[self._ids["qpos"]["finger_left"]] + q[self._ids["qpos"]["finger_right"]]
        return np.concatenate([self.ee_position(), quat_to_euler(self.data.xquat[gid]), [width, self._gripper_cmd]])

    def object_positions(self) -> dict[str, np.ndarray]:
        """World positions of the interactive parts (privileged: for experts and the play agent)."""
        pos = {name: self.data.geom_xpos[g].copy() for name, g in self._ids["geoms"].items()}
        for name in BLOCKS:
            adr = self._ids["qpos"][name]
            pos[name] = self.data.qpos[adr: adr + 3].copy()
        return pos

    def _observation(self) -> dict[str, np.ndarray]:
        obs: dict[str, np.ndarray] = {}
        for key in self.obs_keys:
            if key == "proprio":
                obs[key] = self.proprio().astype(np.float32)
            elif key == "scene":
                obs[key] = self.scene_state().astype(np.float32)
            elif key == "blocks":
                obs[key] = self.blocks_state().astype(np.float32)
            else:
                obs[key] = self.render_camera("static_cam" if key == "rgb_static" else "gripper_cam")
        return obs

    def render_camera(self, camera: str) -> np.ndarray:
        """RGB image (H, W, 3) uint8 from a named camera, lights coloured by their state."""
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
            atexit.register(self.close)  # free the GL context before interpreter teardown
        self.model.geom_rgba[self._ids["led_geom"]] = LED_RGBA[int(self.data.userdata[LED] > 0.5)]
        self.model.geom_rgba[self._ids["bulb_geom"]] = BULB_RGBA[int(self.data.userdata[BULB] > 0.5)]
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render().copy()

    def render(self) -> np.ndarray | None:
        """Static camera frame when render_mode is 'rgb_array'."""
        return self.render_camera("static_cam") if self.render_mode == "rgb_array" else None

    # ----------------------------------------------------------------------------- reset / step
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Random scene (skill precondition when `options['skill']`), or `options['state']` restored."""
        super().reset(seed=seed)
        options = options or {}
        skill = options.get("skill", self.skill)
        mujoco.mj_resetData(self.model, self.data)
        if "state" in options:
            self.set_state(options["state"])
        else:
            self._randomize(skill)
        self._start_scene = self.scene_state()
        self._steps = 0
        self._episode_skill = skill
        return self._observation(), self._info(skill)

    def _randomize(self, skill: str | None) -> None:
        rng = self.np_random
        d, adr = self.data, self._ids["qpos"]
        ranges = dict(SCENE_RANGES)
        if skill is not None:
            ranges.update(SKILLS[skill].precondition)
        for name in JOINTS:
            d.qpos[adr[name]] = rng.uniform(*ranges[name])
        d.userdata[LED] = float(rng.uniform(*ranges["led"]) >= 0.5)
        d.userdata[BULB] = float(d.qpos[adr["switch"]] > (SWITCH_ON_ABOVE + SWITCH_OFF_BELOW) / 2)
        for name, (x, y, yaw) in zip(BLOCKS, sample_block_poses(rng)):
            d.qpos[adr[name]: adr[name] + 7] = [x, y, 0.02, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        palm = rng.uniform([-0.25, -0.22, 0.22], [0.25, -0.05, 0.35])
        quat = euler_to_quat(np.array([0.0, 0.0, rng.uniform(-0.3, 0.3)]))
        d.qpos[adr["gripper"]: adr["gripper"] + 7] = np.concatenate([palm, quat])
        d.mocap_pos[0], d.mocap_quat[0] = palm, quat
        opening = FINGER_OPEN if rng.random() < 0.5 else 0.0
        d.qpos[adr["finger_left"]] = d.qpos[adr["finger_right"]] = opening
        d.ctrl[:] = opening
        self._gripper_cmd = 1.0 if opening > 0 else -1.0
        mujoco.mj_forward(self.model, self.data)

    def step(self, action: np.ndarray):
        """Apply a relative end-effector action for `frame_skip` physics steps."""
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        d, gid = self.data, self._ids["gripper_body"]
        d.mocap_pos[0] = np.clip(d.xpos[gid] + a[:3] * MAX_TRANSLATION, PALM_LOW, PALM_HIGH)
        rpy = quat_to_euler(d.xquat[gid]) + a[3:6] * MAX_ROTATION
        rpy[:2] = np.clip(rpy[:2], -ROLL_PITCH_LIMIT, ROLL_PITCH_LIMIT)
        d.mocap_quat[0] = euler_to_quat(rpy)
        self._gripper_cmd = 1.0 if a[6] >= 0 else -1.0
        d.ctrl[:] = FINGER_OPEN if a[6] >= 0 else 0.0
        mujoco.mj_step(self.model, d, nstep=self.frame_skip)
        mujoco.mj_kinematics(self.model, d)  # poses of the final state (mj_step leaves them one substep behind)
        self._update_lights()
        self._steps += 1
        info = self._info(self._episode_skill)
        success = bool(info.get("success", False))
        reward = float(success)
        terminated = success and self.terminate_on_success
        truncated = self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        return self._observation(), reward, terminated, truncated, info

    def _update_lights(self) -> None:
        d, adr = self.data, self._ids["qpos"]
        button = d.qpos[adr["button"]]
        if button < BUTTON_PRESSED_BELOW and d.userdata[BUTTON_LATCHED] < 0.5:
            d.userdata[LED] = 1.0 - d.userdata[LED]
            d.userdata[BUTTON_LATCHED] = 1.0
        elif button > BUTTON_RELEASED_ABOVE:
            d.userdata[BUTTON_LATCHED] = 0.0
        switch = d.qpos[adr["switch"]]
        if switch > SWITCH_ON_ABOVE:
            d.userdata[BULB] = 1.0
        elif switch < SWITCH_OFF_BELOW:
            d.userdata[BULB] = 0.0

    def _info(self, skill: str | None) -> dict[str, Any]:
        info: dict[str, Any] = {"start_scene": self._start_scene.copy()}
        if skill is not None:
            info["success"] = SKILLS[skill].success(self._start_scene, self.scene_state())
        return info

    def close(self) -> None:
        """Free the offscreen renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
