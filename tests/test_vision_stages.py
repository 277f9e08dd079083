"""The vision variant end to end at a tiny scale: play and demos with both cameras, world model, encoding."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
import yaml

from conftest import REPO, Phase, subprocess_env
from diwa.data.hdf5 import EpisodeReader

VISION = {
    "env": {"obs_keys": ["proprio", "rgb_static", "rgb_gripper"], "image_size": 32},
    "play": {"episodes": 2, "steps_per_episode": 40},
    "demos": {"episodes": 2},
    "world_model": {"obs_keys": ["proprio", "rgb_static", "rgb_gripper"], "deter": 32, "stoch": 4, "classes": 4,
                    "hidden": 32, "cnn_depth": 4, "batch": 2, "seq_len": 8,
                    "steps": 6, "val_every": 3, "eval_context": 2, "eval_horizons": [1, 2, 4], "eval_windows": 2},
}


def _vision_stages(tmp_path: Path, phase: Phase) -> dict[str, str]:
    """The four stages, one process each, in the background while the other tests run."""
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    for section, values in VISION.items():
        params[section].update(values)
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(params))
    env = dict(subprocess_env(tmp_path, phase.environ), DVC_ROOT=str(tmp_path))
    for stage in (["collect_play"], ["collect_demos", "--skill", "turn_on_led"], ["train_world_model"],
                  ["encode_demos", "--skill", "turn_on_led"]):
        proc = phase.popen([sys.executable, "-m", f"stages.{stage[0]}", *stage[1:], "--params", str(path)],
                           cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, f"{stage}: {err[-2000:]}"
    return env


@pytest.mark.slow
@pytest.mark.background.with_args(_vision_stages)
def test_vision_world_model_trains_and_encodes(background: Phase) -> None:
    env, tmp_path = background.result(), background.work
    with EpisodeReader(tmp_path / "data/play.hdf5", required_obs=["rgb_static", "rgb_gripper"]) as reader:
        assert reader.episode(0).obs["rgb_static"].shape == (40, 32, 32, 3)
    metrics = json.loads((tmp_path / "data/metrics/world_model.json").read_text())
    assert set(metrics["open_loop"]["by_key"]) == {"proprio", "rgb_static", "rgb_gripper"}
    with EpisodeReader(tmp_path / "data/latents/turn_on_led.hdf5", kind="latents") as reader:
        assert reader.array("start_features").shape == (2, 32 + 16)
    client = mlflow.MlflowClient(tracking_uri=env["MLFLOW_TRACKING_URI"])
    run = client.search_runs([client.get_experiment_by_name("diwa").experiment_id],
                             "attributes.run_name = 'train_world_model'")[0]
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"open_loop_rgb_static.png", "open_loop_rgb_gripper.png"} <= artifacts
