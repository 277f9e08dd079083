"""The vision variant end to end at a tiny scale: play and demos with both cameras, world model, encoding, the
classifier on its latents, the base policy, the gate, fine-tuning in the prior and evaluation (the paper's setup)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
import yaml

from conftest import REPO, TINY, Phase, subprocess_env
from diwa.data.hdf5 import EpisodeReader

VISION = {
    # scene is recorded for the oracles and the gate's contact chunks; the world model sees proprio and pixels only
    "env": {"obs_keys": ["proprio", "scene", "rgb_static", "rgb_gripper"], "image_size": 32},
    "play": {"episodes": 2, "steps_per_episode": 40},
    "demos": {"episodes": 2},
    "world_model": {"obs_keys": ["proprio", "rgb_static", "rgb_gripper"], "deter": 32, "stoch": 4, "classes": 4,
                    "hidden": 32, "cnn_depth": 4, "batch": 2, "seq_len": 8,
                    "steps": 6, "val_every": 3, "eval_context": 2, "eval_horizons": [1, 2, 4], "eval_windows": 2},
    "dynamics": {"keys": ["proprio", "scene"]},  # only its play range sizes the gate's events (the prior imagines)
    "imagination": {"dynamics": "rssm", "support_radius": None},
    "classifier": {"decoded_keys": None},  # the latent classifier: a vision world model decodes no scene
}
SKILL = "turn_on_led"
SEEDED = ("--skill", SKILL, "--seed", "0")
STAGES = (["collect_play"], ["collect_demos", "--skill", SKILL], ["train_world_model"], ["encode_demos", "--skill", SKILL],
          ["encode_play"], ["train_dynamics"], ["train_classifier", "--skill", SKILL], ["pretrain_policy", *SEEDED],
          ["diagnose_imagination", *SEEDED], ["finetune", *SEEDED], ["evaluate", *SEEDED])


RUN_STAGES = """import importlib, json, sys
from stages.common import run_main
for stage in json.loads(sys.argv[1]):
    print("stage:", stage[0], flush=True)
    run_main(importlib.import_module(f"stages.{stage[0]}").main, stage[1:])
"""


def _vision_stages(tmp_path: Path, phase: Phase) -> dict[str, str]:
    """The stages of one skill, in the background while the other tests run: each stage's main through run_main, as
    `python -m stages.X` calls it, one after another in one process (the tiny DAG tests the command line; ten
    more interpreters, each importing torch, MLflow and MuJoCo, cost ~80 s of the suite's CPU)."""
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    for section in ("dynamics", "classifier", "policy", "finetune", "evaluate", "gate"):
        params[section].update(TINY[section])
    for section, values in VISION.items():
        params[section].update(values)
    params["demos"]["skills"], params["online"]["skills"] = [SKILL], []
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(params))
    env = dict(subprocess_env(tmp_path, phase.environ), DVC_ROOT=str(tmp_path))
    stages = [[*stage, "--params", str(path)] for stage in STAGES]
    proc = phase.popen([sys.executable, "-c", RUN_STAGES, json.dumps(stages)], cwd=REPO, env=env,
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = proc.communicate(timeout=600)
    ran = [line.split()[1] for line in out.splitlines() if line.startswith("stage: ")]
    assert proc.returncode == 0, f"{ran[-1:]}: {err[-2000:]}"  # the stage that failed, its error
    assert ran == [stage[0] for stage in STAGES]
    return env


@pytest.mark.slow
@pytest.mark.background.with_args(_vision_stages)
def test_vision_variant_runs_from_play_to_evaluation(background: Phase) -> None:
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
    # the policy was fine-tuned in the vision model's prior and evaluated in the simulator; the gate scored the prior
    finetune = json.loads((tmp_path / f"data/metrics/finetune/{SKILL}/seed0.json").read_text())
    assert finetune["env_steps"] == 0 and len(finetune["history"]) == TINY["finetune"]["iterations"]
    evaluation = json.loads((tmp_path / f"data/metrics/eval/{SKILL}/seed0.json").read_text())
    assert evaluation["imagination_dynamics"] == "rssm"
    assert {"base", "finetuned"} <= set(evaluation)
    gate = json.loads((tmp_path / f"data/metrics/gate/{SKILL}/seed0.json").read_text())
    assert gate["chunks"]["ee_error_free_cm"] is not None or gate["chunks"]["ee_error_contact_cm"] is not None
    assert gate["chunks"]["false_events_per_100_chunks"] is None  # the vision model decodes no scene
