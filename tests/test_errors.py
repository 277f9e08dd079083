"""Bad input gives one clear error line and a non-zero exit code, never a traceback."""
from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from conftest import REPO
from diwa.data.hdf5 import Episode, EpisodeWriter


def _run(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)


def _error_line(code: int | str | None, stderr: str, *fragments: str) -> None:
    """Exit code 2 and one 'error:' line holding every fragment, no traceback."""
    assert code == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("error: ") and "Traceback" not in stderr
    for fragment in fragments:
        assert fragment in lines[0]


def _one_error_line(proc: subprocess.CompletedProcess[str], *fragments: str) -> None:
    _error_line(proc.returncode, proc.stderr, *fragments)


@pytest.fixture
def stage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                monkeypatch: pytest.MonkeyPatch) -> Callable[..., None]:
    """stage_error(module, args, *fragments): stage `module`'s main run in-process through run_main, as `python -m
    stages.<module>` runs it (one subprocess test keeps that path), must give _error_line. MLflow, were it reached,
    in tmp."""
    import importlib

    from stages.common import run_main

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")

    def check(module: str, args: list[str], *fragments: str) -> None:
        main = importlib.import_module(f"stages.{module}").main
        capsys.readouterr()
        with pytest.raises(SystemExit) as stopped:
            run_main(main, args)
        _error_line(stopped.value.code, capsys.readouterr().err, *fragments)

    return check


def _params_with(tmp_path: Path, section: str, key: str, value: object) -> Path:
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params[section][key] = value
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(params))
    return path


def test_unknown_params_key(tmp_path: Path, run_env: dict[str, str]) -> None:  # the real `python -m stages.X` path
    bad = _params_with(tmp_path, "play", "episodez", 3)
    proc = _run(["-m", "stages.collect_play", "--params", str(bad)], run_env)
    _one_error_line(proc, "play.episodez: unknown key", "allowed:", "episodes")


def test_wrong_type(tmp_path: Path, stage_error: Callable[..., None]) -> None:
    bad = _params_with(tmp_path, "play", "episodes", "many")
    stage_error("collect_play", ["--params", str(bad)], "play.episodes", "integer", "'many'")


def test_bad_override_and_unknown_skill(stage_error: Callable[..., None]) -> None:
    stage_error("collect_demos", ["--skill", "open_drawer", "--set", "demos.nope=1"], "demos.nope")
    stage_error("collect_demos", ["--skill", "fly"], "fly not in env 'playtable'")


@pytest.fixture
def demo_file(tmp_path: Path) -> Path:
    path = tmp_path / "demo.hdf5"
    with EpisodeWriter(path, kind="demos", env_name="playtable", skill="open_drawer") as writer:
        for _ in range(2):
            writer.add(Episode(obs={"scene": np.zeros((6, 3), np.float32)}, actions=np.zeros((6, 7), np.float32),
                               states=np.zeros((6, 4)), success=np.arange(6) > 3))
    return path


def test_inspect_valid_file(demo_file: Path, run_env: dict[str, str]) -> None:
    proc = _run(["-m", "diwa", "inspect", str(demo_file)], run_env)
    assert proc.returncode == 0, proc.stderr
    assert "episodes 2, frames 12" in proc.stdout


def test_truncated_hdf5(demo_file: Path, run_env: dict[str, str]) -> None:
    data = demo_file.read_bytes()
    demo_file.write_bytes(data[: len(data) // 2])
    proc = _run(["-m", "diwa", "inspect", str(demo_file)], run_env)
    _one_error_line(proc, str(demo_file), "truncated")


def test_missing_dataset_key(demo_file: Path, run_env: dict[str, str]) -> None:
    with h5py.File(demo_file, "a") as f:
        del f["data/demo_1/actions"]
    proc = _run(["-m", "diwa", "inspect", str(demo_file)], run_env)
    _one_error_line(proc, str(demo_file), "/data/demo_1 is missing 'actions'")


def test_experts_json_last_line(run_env: dict[str, str]) -> None:
    import json

    from diwa.config import load_stage_params
    from diwa.data.collect import expert_success_rates
    from diwa.envs import get_env_spec

    skills = ["turn_on_led", "open_drawer"]
    proc = _run(["-m", "diwa", "experts", "--episodes", "2", "--skills", *skills, "--seed", "7", "--json"], run_env)
    assert proc.returncode == 0, proc.stderr
    rates = json.loads(proc.stdout.strip().splitlines()[-1])
    # the same experts run here, in-process, from the same params.yaml settings: the CLI reports exactly their rates
    params = load_stage_params(REPO / "params.yaml", ["env", "demos"], [])
    spec = get_env_spec(params.env.name)
    env = spec.make_env(obs_keys=[k for k in params.env.obs_keys if not k.startswith("rgb_")],
                        image_size=params.env.image_size, **params.env.options)
    expected = expert_success_rates(spec, env, skills, episodes=2, max_steps=params.demos.max_steps, seed=7,
                                    noise=params.demos.expert_noise)
    assert list(rates) == skills and rates == expected
    assert all(v in (0.0, 0.5, 1.0) for v in rates.values()) and sum(rates.values()) > 0  # k/2, and experts work


def test_misspelt_section_and_bad_agent_option(tmp_path: Path, stage_error: Callable[..., None]) -> None:
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["dynamcs"] = params.pop("dynamics")  # not collect_play's section, yet a typo there must not go unnoticed
    bad = tmp_path / "params.yaml"
    bad.write_text(yaml.safe_dump(params))
    stage_error("collect_play", ["--params", str(bad)],
                "dynamcs: unknown key (allowed: classifier, demos, device, dynamics, env,")
    stage_error("collect_play", ["--set", "play.agent_options.fumble_prob=2"],
                "play.agent_options.fumble_prob: must be <= 1.0, got 2")


def test_negative_seed(stage_error: Callable[..., None]) -> None:
    stage_error("pretrain_policy", ["--skill", "open_drawer", "--seed", "-1"],
                "--seed: must be >= 0, got -1 (params seeds: [0])")


@pytest.mark.parametrize("args, fragment", [
    (["--noise", "-1"], "--noise: must be >= 0, got -1.0"),
    (["--seed", "-3"], "--seed: must be >= 0, got -3"),
    (["--skills", "open_drawer", "fly"], "--skills: fly not in env 'playtable' (allowed: open_drawer,"),
])
def test_experts_bad_flags(args: list[str], fragment: str, run_env: dict[str, str]) -> None:
    proc = _run(["-m", "diwa", "experts", "--episodes", "1", *args], run_env)
    _one_error_line(proc, fragment)
