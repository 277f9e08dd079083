"""The env contract around the code: MuJoCo as PlayTable's pinned extra, and the env module as a DVC dependency."""
from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
import yaml

from conftest import REPO, Phase, subprocess_env
from diwa.envs import mujoco_pin
from diwa.envs.provenance import env_fingerprint, module_sources
from diwa.errors import ConfigError


def test_mujoco_is_playtables_extra_not_a_hard_dependency() -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert not any(d.startswith("mujoco") for d in project["dependencies"])
    assert project["optional-dependencies"]["playtable"] == [f"mujoco=={mujoco_pin.MUJOCO_VERSION}"]
    assert '-e ".[dev,playtable]"' in (REPO / "scripts" / "setup.sh").read_text()  # make installs the pin


def test_a_missing_or_other_mujoco_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    def missing(name: str) -> str:
        raise metadata.PackageNotFoundError(name)

    monkeypatch.setattr(mujoco_pin.metadata, "version", missing)
    with pytest.raises(ConfigError, match=r"env playtable needs mujoco==4\.0\.1, which is not installed: "
                                          r"pip install -e '\.\[playtable\]'"):
        mujoco_pin.require_mujoco()
    monkeypatch.setattr(mujoco_pin.metadata, "version", lambda name: "3.3.0")
    monkeypatch.delenv(mujoco_pin.UNPINNED, raising=False)
    with pytest.raises(ConfigError, match=r"needs mujoco==4\.0\.1 \(the version its recorded data came from\), "
                                          r"found 3\.3\.0"):
        mujoco_pin.require_mujoco()
    monkeypatch.setenv(mujoco_pin.UNPINNED, "1")
    with pytest.warns(UserWarning, match="found 3.3.0"):
        assert mujoco_pin.require_mujoco().__name__ == "mujoco"


def test_the_playtable_spec_and_params_load_without_importing_mujoco() -> None:
    code = ("import sys; from diwa.config import load_params; p = load_params('params.yaml'); "
            "from diwa.envs import get_env_spec; s = get_env_spec('playtable'); "
            "print(s.obs_keys, s.cameras, 'mujoco' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True).stdout
    assert out.strip() == ("('proprio', 'scene', 'blocks', 'rgb_static', 'rgb_gripper') "
                           "('static_cam', 'gripper_cam') False")


def test_the_fingerprint_follows_an_external_env_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert env_fingerprint("playtable")["packages"] == {"mujoco": metadata.version("mujoco")}
    source = (REPO / "tests" / "external_env.py").read_text()
    (tmp_path / "moved_env.py").write_text(source)
    monkeypatch.syspath_prepend(str(tmp_path))
    first = env_fingerprint("moved_env:register")
    assert first["spec_name"] == "point_reach" and list(first["sources"]) == ["moved_env.py"]
    (tmp_path / "moved_env.py").write_text(source.replace("0.05 * np.clip", "0.04 * np.clip"))
    assert module_sources("moved_env")["moved_env.py"] != first["sources"]["moved_env.py"]  # an edit is seen
    package = tmp_path / "robotpkg"
    (package / "sim").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "sim" / "scene.xml").write_text("<mujoco/>")
    (package / "adapter.py").write_text("x = 1\n")
    assert sorted(module_sources("robotpkg.adapter")) == ["robotpkg/__init__.py", "robotpkg/adapter.py",
                                                          "robotpkg/sim/scene.xml"]  # the whole package's files


def test_every_stage_that_builds_the_env_depends_on_env_json() -> None:
    dag = {name: stage for dvcfile in ("dvc.yaml", "language/dvc.yaml")  # the default and the language pipeline
           for name, stage in yaml.safe_load((REPO / dvcfile).read_text())["stages"].items()}
    assert dag["env_info"]["always_changed"] is True and dag["env_info"]["params"] == ["env.name"]
    readers = sorted(p.stem for p in (REPO / "stages").glob("*.py")
                     if re.search(r"\b(get_env_spec|skill_spec)\(", p.read_text()) and p.stem != "common")
    assert readers == ["collect_demos", "collect_play", "diagnose_imagination", "embed_instructions", "encode_play",
                       "evaluate", "evaluate_language", "finetune", "finetune_language", "finetune_online",
                       "train_classifier"]
    for stage in readers:
        body = dag[stage].get("do", dag[stage])
        assert "data/env.json" in body["deps"], stage


ENV_DAG = '''\
stages:
  env_info:
    cmd: python -m stages.env_info
    always_changed: true
    params:
      - env.name
    outs:
      - data/env.json:
          cache: false
  uses_env:
    cmd: python -c "import shutil; shutil.copy('data/env.json', 'built.json')"
    deps:
      - data/env.json
    outs:
      - built.json
'''


def _edit_the_env_module(tmp_path: Path, phase: Phase) -> list[list[str]]:
    """Three `dvc repro`s of ENV_DAG around an edit of its env module outside the repo, in the background while the
    other tests run: the stages each one ran."""
    repo, module = tmp_path / "r", tmp_path / "pkg" / "moved_env.py"
    repo.mkdir()
    module.parent.mkdir()
    module.write_text((REPO / "tests" / "external_env.py").read_text())
    base = subprocess_env(tmp_path, phase.environ)
    env = dict(base, PYTHONPATH=f"{module.parent}{':'}{base['PYTHONPATH']}")
    phase.run(["git", "init", "-q"], repo, env)
    phase.run(["dvc", "init", "-q"], repo, env)
    (repo / "dvc.yaml").write_text(ENV_DAG)
    (repo / "params.yaml").write_text("env: {name: 'moved_env:register', obs_keys: [proprio, scene]}\n")

    def repro() -> list[str]:
        return re.findall(r"Running stage '([^']+)'", phase.run(["dvc", "repro"], repo, env, timeout=300).stdout)

    ran = [repro(), repro()]
    module.write_text(module.read_text().replace("0.05 * np.clip", "0.04 * np.clip"))
    return [*ran, repro()]


@pytest.mark.slow
@pytest.mark.background.with_args(_edit_the_env_module)
def test_editing_the_external_env_module_reruns_what_builds_the_env(background: Phase) -> None:
    first, second, edited = background.result()
    assert first == ["env_info", "uses_env"]
    assert second == ["env_info"]  # the fingerprint is taken again, the same: nothing that builds the env re-runs
    assert edited == ["env_info", "uses_env"]  # the module outside the repo changed: its users re-run


def test_the_gate_names_untracked_scene_dims_as_mlflow_accepts() -> None:
    import external_env
    from mlflow.utils.validation import _validate_metric_name
    from stages.diagnose_imagination import _scene_names

    names = _scene_names(external_env.register(), "scene", 2)
    assert names == ["point_x", "scene_1"]  # a tracked 1-dim object by its name, the rest key_i
    for name in names:
        _validate_metric_name(f"chunks/events/{name}/real")
