"""Recording episodes: bit-for-bit determinism, exact replay from stored states, demo labels, registry."""
from __future__ import annotations

import numpy as np
import pytest

from diwa.data.collect import DemoStats, demo_episodes, play_episodes
from diwa.data.hdf5 import EpisodeReader, EpisodeWriter, file_digest
from diwa.envs import EnvSpec, check_skills, get_env_spec
from diwa.errors import ConfigError


def _write_play(path, seed: int, obs_keys=("proprio", "scene")) -> None:
    spec = get_env_spec("playtable")
    env = spec.make_env(obs_keys=list(obs_keys), image_size=32)
    with EpisodeWriter(path, kind="play", env_name=spec.name) as writer:
        for episode in play_episodes(spec, env, episodes=2, steps=40, seed=seed):
            writer.add(episode)


def test_same_seed_same_file_bit_for_bit(tmp_path) -> None:
    _write_play(tmp_path / "a.hdf5", seed=3)
    _write_play(tmp_path / "b.hdf5", seed=3)
    _write_play(tmp_path / "c.hdf5", seed=4)
    assert file_digest(tmp_path / "a.hdf5") == file_digest(tmp_path / "b.hdf5")
    assert file_digest(tmp_path / "a.hdf5") != file_digest(tmp_path / "c.hdf5")


def test_replaying_stored_actions_from_stored_state_reproduces_observations(tmp_path) -> None:
    _write_play(tmp_path / "play.hdf5", seed=1, obs_keys=("proprio", "scene", "rgb_static"))
    env = get_env_spec("playtable").make_env(obs_keys=["proprio", "scene", "rgb_static"], image_size=32)
    with EpisodeReader(tmp_path / "play.hdf5", kind="play") as reader:
        for episode in reader:
            obs, _ = env.reset(options={"state": episode.states[0]})
            for t in range(episode.length - 1):
                for key in ("proprio", "scene", "rgb_static"):
                    np.testing.assert_array_equal(obs[key], episode.obs[key][t], err_msg=f"{key} at t={t}")
                np.testing.assert_array_equal(env.unwrapped.get_state(), episode.states[t])
                obs, *_ = env.step(episode.actions[t])


def test_demos_are_labelled_per_frame_and_end_after_success() -> None:
    spec = get_env_spec("playtable")
    env = spec.make_env(obs_keys=["proprio", "scene"])
    stats = DemoStats()
    demos = list(demo_episodes(spec, env, "open_drawer", episodes=3, max_steps=72, seed=0, noise=0.1,
                               post_success_steps=4, stats=stats))
    assert len(demos) == 3 and stats.attempts >= 3
    for demo in demos:
        first = int(np.argmax(demo.success))
        assert not demo.success[0] and demo.success[first]
        assert demo.length == first + 5  # the success frame and 4 more
        drawer = demo.obs["scene"][:, 0]
        assert drawer[-1] - drawer[0] >= 0.08  # the oracle agrees with the stored scene state


def test_external_environment_from_an_import_path() -> None:
    spec = get_env_spec("external_env:register")
    assert isinstance(spec, EnvSpec) and spec.name == "point_reach"
    env = spec.make_env(obs_keys=["proprio"])
    stats = DemoStats()
    demos = list(demo_episodes(spec, env, "reach_right", episodes=2, max_steps=40, seed=0, noise=0.0,
                               post_success_steps=0, stats=stats))
    assert len(demos) == 2 and (stats.attempts, stats.successes) == (2, 2)  # the noiseless expert never fails
    for demo in demos:
        assert set(demo.obs) == {"proprio"} and demo.actions.shape == (demo.length, 2)
        x = demo.obs["proprio"][:, 0]
        # GoRight moves +0.05 per step from its random start: the first frame past x = 0.9 is the last one kept
        steps = int(np.floor((0.9 - x[0]) / 0.05)) + 1
        assert demo.length == steps + 1 and x[-1] > 0.9 >= x[-2]
        np.testing.assert_allclose(np.diff(x), 0.05, atol=1e-6)
        assert demo.success[-1] and not demo.success[:-1].any()  # success labelled per frame, stop right there
    assert demos[0].obs["proprio"][0, 0] != demos[1].obs["proprio"][0, 0]  # each attempt has its own start


def test_unknown_env_and_skill_give_config_errors() -> None:
    with pytest.raises(ConfigError, match="unknown environment 'nope'.*playtable"):
        get_env_spec("nope")
    with pytest.raises(ConfigError, match="cannot import"):
        get_env_spec("no_such_module:register")
    with pytest.raises(ConfigError, match="open_door not in env 'playtable'"):
        check_skills(get_env_spec("playtable"), ["open_door"])
