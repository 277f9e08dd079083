"""`diwa check-env`: PlayTable and the external test env pass; envs that break the contract fail on the right line."""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

import external_env
from diwa.cli import main
from diwa.envs import EnvSpec, get_env_spec, register
from diwa.envs.check import FAIL, PASS, SKIP, CheckSettings, check_env
from diwa.errors import ConfigError

FAST = CheckSettings(skills=["open_drawer", "turn_on_led"], episodes=2, noise=0.1, replay_steps=10)


def _by_name(results) -> dict[str, object]:
    return {r.name: r for r in results}


def test_playtable_passes_every_check() -> None:
    results = _by_name(check_env(get_env_spec("playtable"), FAST))
    assert list(results) == ["build", "observations", "state round-trip", "seeding", "oracle agreement", "experts",
                             "cameras"]
    assert all(r.status == PASS for name, r in results.items() if name != "cameras"), \
        [r.line() for r in results.values()]
    assert results["cameras"].status == SKIP  # no OpenGL needed unless asked (--render)
    assert "proprio (8,), scene (6,), blocks (21,)" in results["observations"].detail
    assert "open_drawer 2/2" in results["experts"].detail


class WrongDims(external_env.PointReach):
    """Observes 'scene' with 3 dims where the spec declares 2."""

    def _obs(self):
        obs = super()._obs()
        if "scene" in obs:
            obs["scene"] = np.append(obs["scene"], np.float32(0.0))
        return obs


class ForgetfulState(external_env.PointReach):
    """Carries a velocity that get_state leaves out: a restored state does not replay."""

    def reset(self, *, seed=None, options=None):
        self.vel = np.zeros(2)
        return super().reset(seed=seed, options=options)

    def step(self, action):
        self.vel = 0.5 * self.vel + np.clip(action, -1, 1)
        return super().step(self.vel)


class GrowingState(external_env.PointReach):
    """Keeps a command that is (1,) after reset and (2,) after a step (as robosuite's Panda gripper does)."""

    def reset(self, *, seed=None, options=None):
        self.command = np.zeros(1)
        return super().reset(seed=seed, options=options)

    def step(self, action):
        self.command = np.zeros(2)
        return super().step(action)

    def get_state(self):
        return np.concatenate([self.pos, self.command])

    def set_state(self, state):
        self.pos, self.command = np.array(state[:2], dtype=np.float64), np.array(state[2:])


class LenientSuccess(external_env.PointReach):
    """Says success past x = 0.8, where the skill's oracle asks for x > 0.9."""

    def _info(self, skill):
        return {"success": bool(self.pos[0] > 0.8)} if skill else {}


def _spec(env_cls: type, name: str) -> EnvSpec:
    return dataclasses.replace(external_env.register(), name=name, make_env=env_cls)


@pytest.mark.parametrize("env_cls, failing, detail", [
    (WrongDims, "observations", "scene has shape (3,), the spec declares (2,)"),
    (ForgetfulState, "state round-trip", "step 1 of the replay: 'proprio' differs"),
    (GrowingState, "state round-trip", "get_state() is (3,) after reset but (4,) after 5 steps"),
    (LenientSuccess, "oracle agreement", "reach_right expert episode 0 step"),
])
def test_a_broken_env_fails_on_its_own_line(env_cls: type, failing: str, detail: str) -> None:
    results = _by_name(check_env(_spec(env_cls, f"broken_{failing}"), CheckSettings(episodes=3)))
    assert results[failing].status == FAIL and detail in results[failing].detail, results[failing].line()
    assert results["build"].status == PASS and results["seeding"].status == PASS  # only its own contract broken
    assert [n for n, r in results.items() if r.status == FAIL] == [failing]


def test_an_expert_below_the_threshold_fails() -> None:
    spec = dataclasses.replace(external_env.register(), name="lazy_expert",
                               make_expert=lambda skill, env, rng, noise: external_env.Wander(rng, noise))
    results = _by_name(check_env(spec, CheckSettings(episodes=4, max_steps=10)))
    assert results["experts"].status == FAIL and "reach_right 0/4: reach_right below 0.80" in results["experts"].detail
    assert results["oracle agreement"].status == PASS


def test_registration_rejects_inconsistent_declarations() -> None:
    good = external_env.register()
    with pytest.raises(ConfigError, match=r"env 'odd': oracle_keys: 'goal' not among the vector observations of "
                                          r"env 'odd' \(valid: proprio, scene\)"):
        register(dataclasses.replace(good, name="odd", oracle_keys=("goal",)))
    with pytest.raises(ConfigError, match=r"image 'rgb' is rendered from camera 'top', not one of its cameras "
                                          r"\(none declared\)"):
        register(dataclasses.replace(good, name="odd", images={"rgb": "top"}))
    with pytest.raises(ConfigError, match=r"obs_shapes\['scene'\] must be a 1-D shape like \(8,\), got 2"):
        register(dataclasses.replace(good, name="odd", obs_shapes={"proprio": (2,), "scene": 2}))


def test_cli_prints_one_line_per_check_and_exits_nonzero_on_a_failure(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # no params.yaml here: the spec's defaults
    main(["check-env", "external_env:register", "--episodes", "2"])
    out = capsys.readouterr().out
    assert "PASS state round-trip" in out and out.rstrip().endswith("OK: every check passed")
    module = tmp_path / "lenient_env.py"
    module.write_text("import dataclasses, external_env\nfrom test_check_env import LenientSuccess\n\n"
                      "def register():\n    return dataclasses.replace(external_env.register(), name='lenient', "
                      "make_env=LenientSuccess)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(SystemExit) as exit_info:
        main(["check-env", "lenient_env:register", "--episodes", "2"])
    out = capsys.readouterr().out
    assert exit_info.value.code == 1
    assert any(line.startswith("FAIL oracle agreement: reach_right expert episode 0") for line in out.splitlines())
    assert "FAILED: 1 check(s)" in out
    sys.modules.pop("lenient_env", None)


def test_the_robosuite_example_passes(monkeypatch: pytest.MonkeyPatch) -> None:
    """examples/robosuite_env.py (robosuite 1.5 on MuJoCo 3.x: its own venv, docs/envs.md); skipped without it."""
    pytest.importorskip("robosuite")
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "examples"))
    results = _by_name(check_env(get_env_spec("robosuite_env:register"),
                                 CheckSettings(episodes=2, max_steps=60, replay_steps=10)))
    assert all(r.status != FAIL for r in results.values()), [r.line() for r in results.values()]


def test_cli_checks_env_options_by_the_specs_model(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["check-env", "playtable", "--option", "frame_skip=0", "--skills", "turn_on_led"])
    assert exit_info.value.code == 2
    assert "error: --option: frame_skip: must be >= 1, got 0" in capsys.readouterr().err
