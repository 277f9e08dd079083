"""PlayTable env: spaces, preconditions, oracles, exact state restore, rendering on demand."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from diwa.envs.playtable import BLOCKS, SCENE_DIM, SCENE_INDEX, PlayTableEnv
from diwa.envs.skills import SKILLS, moved, switched


def test_gymnasium_registration_and_spaces() -> None:
    env = gym.make("diwa/PlayTable-v0", obs_keys=["proprio", "scene"])
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (7,)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert obs["scene"].shape == (SCENE_DIM,)


def test_unknown_observation_key_is_rejected() -> None:
    with pytest.raises(ValueError, match="depth"):
        PlayTableEnv(obs_keys=["proprio", "depth"])


@pytest.mark.parametrize("skill", list(SKILLS))
def test_reset_meets_skill_precondition_and_not_yet_successful(skill: str) -> None:
    env = PlayTableEnv(skill=skill)
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        assert info["success"] is False
        scene = obs["scene"]
        for var, (low, high) in SKILLS[skill].precondition.items():
            value = scene[SCENE_INDEX[var]]
            if var == "led":
                assert (value > 0.5) == (low >= 0.5)
            else:
                assert low - 1e-3 <= value <= high + 1e-3


def test_random_resets_vary_objects_and_keep_blocks_on_the_table() -> None:
    env = PlayTableEnv()
    observations = [env.reset(seed=s)[0] for s in range(20)]
    scenes = np.stack([o["scene"] for o in observations])
    assert scenes[:, SCENE_INDEX["drawer"]].std() > 0.02
    assert scenes[:, SCENE_INDEX["slider"]].std() > 0.03
    assert 0 < scenes[:, SCENE_INDEX["led"]].mean() < 1
    block_z = np.stack([o["blocks"] for o in observations])[:, [7 * i + 2 for i in range(len(BLOCKS))]]
    np.testing.assert_allclose(block_z, 0.02, atol=2e-3)


def test_oracles_use_deltas_from_the_start() -> None:
    start, now = np.zeros(SCENE_DIM), np.zeros(SCENE_DIM)
    opened = moved("drawer", +1, 0.08)
    now[SCENE_INDEX["drawer"]] = 0.07
    assert not opened(start, now)
    now[SCENE_INDEX["drawer"]] = 0.09
    assert opened(start, now)
    start[SCENE_INDEX["drawer"]] = 0.05  # same end state, smaller delta: not a success
    assert not opened(start, now)
    on = switched("led", 1.0)
    now[SCENE_INDEX["led"]] = 1.0
    assert on(start, now)
    start[SCENE_INDEX["led"]] = 1.0  # already on at the start: turning it "on" did nothing
    assert not on(start, now)


def test_button_press_toggles_led_once_per_press() -> None:
    env = PlayTableEnv(obs_keys=["proprio", "scene"])
    obs, _ = env.reset(seed=3, options={"skill": "turn_on_led"})
    button = env.object_positions()["button_cap"]
    leds = []
    for _ in range(40):  # hover above the button, press down, come back up: one toggle
        ee = env.ee_position()
        target = np.array([button[0], button[1], 0.1 if len(leds) < 20 or len(leds) >= 30 else 0.01])
        action = np.zeros(7)
        action[:3] = np.clip((target - ee) / 0.02, -1, 1)
        action[6] = -1
        obs, *_ = env.step(action)
        leds.append(obs["scene"][SCENE_INDEX["led"]])
    assert leds[0] == 0.0 and leds[-1] == 1.0
    assert np.count_nonzero(np.diff(leds)) == 1


def test_set_state_restores_exactly() -> None:
    env_a, env_b = PlayTableEnv(), PlayTableEnv()
    env_a.reset(seed=7)
    rng = np.random.default_rng(0)
    for _ in range(10):
        env_a.step(rng.uniform(-1, 1, 7))
    state = env_a.get_state()
    env_b.reset(options={"state": state})
    actions = rng.uniform(-1, 1, (15, 7))
    for action in actions:
        obs_a, *_ = env_a.step(action)
        obs_b, *_ = env_b.step(action)
        np.testing.assert_array_equal(obs_a["proprio"], obs_b["proprio"])
        np.testing.assert_array_equal(obs_a["scene"], obs_b["scene"])


def test_no_renderer_without_rgb_keys(monkeypatch: pytest.MonkeyPatch) -> None:
    import mujoco

    def fail(*args, **kwargs):
        raise AssertionError("a renderer was created although no rgb key was asked for")

    monkeypatch.setattr(mujoco, "Renderer", fail)
    env = PlayTableEnv(obs_keys=["proprio", "scene"])
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.zeros(7))


def test_rgb_cameras_render_headless_and_show_the_led() -> None:
    env = PlayTableEnv(obs_keys=["rgb_static", "rgb_gripper"], image_size=32)
    obs, _ = env.reset(seed=0, options={"skill": "turn_on_led"})
    for key in ("rgb_static", "rgb_gripper"):
        assert obs[key].shape == (32, 32, 3) and obs[key].dtype == np.uint8
        assert obs[key].std() > 5  # a real picture, not a blank buffer
    off = env.render_camera("static_cam").astype(int)
    env.data.userdata[0] = 1.0  # LED on
    on = env.render_camera("static_cam").astype(int)
    assert np.abs(on - off).sum() > 0
    env.close()


def test_play_agent_options_model_has_the_agents_names_and_defaults() -> None:
    """params play.agent_options is checked by PlayAgentOptions: the same keywords as PlayAgent, the same defaults."""
    import inspect

    from diwa.envs import get_env_spec
    from diwa.envs.play import PlayAgent
    from diwa.envs.registry import PlayAgentOptions

    signature = inspect.signature(PlayAgent).parameters
    agent = {k: list(p.default) if isinstance(p.default, tuple) else p.default
             for k, p in signature.items() if k not in ("rng", "noise")}
    assert agent == PlayAgentOptions().model_dump()
    assert get_env_spec("playtable").play_options is PlayAgentOptions
    for bad in ({"fumble_offset": [0.06, 0.02]}, {"tilt_max": -0.1}, {"fumble_prob": 1.5}):  # the agent agrees
        with pytest.raises(ValueError, match=next(iter(bad))):
            PlayAgentOptions(**bad)
        with pytest.raises(ValueError, match=next(iter(bad))):
            PlayAgent(np.random.default_rng(0), **bad)


def test_checking_agent_options_does_not_import_mujoco() -> None:
    """Loading params checks play.agent_options without building PlayTable: a render backend can still be chosen."""
    import subprocess
    import sys

    from conftest import REPO

    code = ("import sys; from diwa.config import load_params; "
            "p = load_params('params.yaml', ['play.agent_options.tilt_max=0.5']); "
            "print(p.play.agent_options['tilt_max'], 'mujoco' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["0.5", "False"]
