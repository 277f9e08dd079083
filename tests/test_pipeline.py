"""End to end: `dvc repro` of the tiny pipeline in a fresh copy of the repo, then a no-op second run."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import torch

import pytest
import yaml

from conftest import TINY, Phase, copy_repo, subprocess_env
from diwa.data.hdf5 import EpisodeReader
from diwa.evaluation import wilson_interval



def _tiny_pipeline(work: Path, phase: Phase) -> dict:
    """The test's subprocesses, in the background while the other tests run: a fresh copy of the repo at the tiny
    scale, `dvc repro` killed while the world model trains, the `dvc repro` that resumes it, a no-op third one."""
    work = work / "repo"
    work.mkdir()
    copy_repo(work)
    params = yaml.safe_load((work / "params.yaml").read_text())
    for section, values in TINY.items():
        params[section].update(values)
    # one seed: the seeds fan-out is tested on the DAG (tests/test_flow.py) and the pooling on the report
    # (tests/test_report.py); a second seed here cost 9 stage processes (~80 s of the suite's critical path)
    (work / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (work / "dvc.lock").unlink(missing_ok=True)
    env = dict(subprocess_env(work.parent, phase.environ), DIWA_PIPELINE_RUN_ID="tiny-e2e", GIT_AUTHOR_NAME="t",
               GIT_AUTHOR_EMAIL="t@t", GIT_COMMITTER_NAME="t", GIT_COMMITTER_EMAIL="t@t")
    phase.run(["git", "init", "-q"], work, env)
    phase.run(["git", "add", "-A"], work, env)
    phase.run(["git", "commit", "-qm", "tiny"], work, env)

    # Kill the whole `dvc repro` (SIGKILL) while the world model trains: no partial artifact is left,
    # and the next `dvc repro` resumes from the last checkpoint.
    killed = phase.popen(["dvc", "repro"], cwd=work, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    checkpoint = work / "data/checkpoints/world_model.pt"
    deadline = time.monotonic() + 300
    while not checkpoint.exists() and killed.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert checkpoint.exists(), "no checkpoint appeared before the stage ended"
    time.sleep(0.5)
    os.killpg(killed.pid, signal.SIGKILL)
    killed.wait()
    assert not (work / "data/world_model.pt").exists()
    torch.load(checkpoint, weights_only=True)  # the checkpoint itself is whole: written aside, then renamed
    # SIGKILL may land inside a save and leave its <name>.tmp-<pid>; the next run sweeps such files away.

    # the whole rest of the DAG in one command, beside the rest of the suite: 600 s was too short on a busy machine
    resumed = phase.run(["dvc", "repro"], work, env, timeout=1800)
    assert "resuming from data/checkpoints/world_model.pt at step" in resumed.stdout + resumed.stderr
    # the no-op run: before the assertions on the outputs, which it does not touch (it runs env_info only)
    second = phase.run(["dvc", "repro"], work, env)
    # the language pipeline, on demand: it reads the default one's outputs and re-runs none of them
    language = phase.run(["dvc", "repro", "language/dvc.yaml"], work, env)
    return {"work": work, "env": env, "params": params, "second": second, "language": language}


@pytest.mark.slow
@pytest.mark.background.with_args(_tiny_pipeline, lane="pipeline")  # the longest: a lane of its own
def test_dvc_repro_tiny_pipeline_then_up_to_date(background: Phase, capsys: pytest.CaptureFixture[str]) -> None:
    done = background.result()
    work, env, params = done["work"], done["env"], done["params"]
    print(f"\ntiny pipeline's dvc repro runs (in the background): {background.seconds:.0f} s")
    checkpoint = work / "data/checkpoints/world_model.pt"
    assert not checkpoint.exists()  # removed once the model is written
    assert not list((work / "data").rglob("*.tmp-*")), "a partial file was left behind"
    play = json.loads((work / "data/metrics/play.json").read_text())
    assert play["frames"] == 180 and play["episodes"] == 3 and "drawer" in play["object_motion_fraction"]
    dynamics = json.loads((work / "data/metrics/dynamics.json").read_text())
    assert dynamics["horizons_in_chunks"] == [1, 2] and set(dynamics["forecast"]) == {"proprio", "scene"}
    assert dynamics["members"] == 2  # an ensemble: fine-tuning and evaluation imagine with a member per chunk
    assert all(len(errs["model_error"]) == 2 for errs in dynamics["forecast"].values())
    wm = json.loads((work / "data/metrics/world_model.json").read_text())
    assert wm["open_loop"]["horizons"] == [1, 2, 4, 8] and len(wm["open_loop"]["model_error"]) == 4
    assert np.isfinite(wm["val_loss"])
    with EpisodeReader(work / "data/latents/open_drawer.hdf5", kind="latents") as reader:
        assert reader.num_episodes == 3 and reader.array("start_features").shape == (3, 32 + 16)
        assert reader.episode(0).obs["features"].shape[1] == 48
    for skill in TINY["demos"]["skills"]:
        metrics = json.loads((work / f"data/metrics/demos/{skill}.json").read_text())
        assert metrics["episodes"] == 3 and 0 < metrics["expert_success_rate"] <= 1
        with EpisodeReader(work / f"data/demos/{skill}.hdf5", kind="demos") as reader:
            assert reader.num_episodes == 3 and reader.attrs["skill"] == skill
    assert (work / "data/plots/play_motion.png").stat().st_size > 1000
    for skill in TINY["demos"]["skills"]:
        classifier = json.loads((work / f"data/metrics/classifier/{skill}.json").read_text())
        assert {"precision", "recall", "f1", "auroc", "imagination"} <= set(classifier)
        key = f"{skill}/seed0"
        pretrain = json.loads((work / f"data/metrics/pretrain/{key}.json").read_text())
        assert pretrain["epochs"] == 3 and np.isfinite(pretrain["final_loss"])
        finetune = json.loads((work / f"data/metrics/finetune/{key}.json").read_text())
        assert finetune["env_steps"] == 0 and finetune["iterations"] == 2
        assert {"first", "last"} <= set(finetune["imagined_success_rate"])
        evaluation = json.loads((work / f"data/metrics/eval/{key}.json").read_text())
        for name in ("base", "finetuned"):
            e = evaluation[name]
            assert e["episodes"] == 3 and e["success_rate"] == sum(e["per_episode_success"]) / 3
            assert (e["ci_low"], e["ci_high"]) == pytest.approx(wilson_interval(e["successes"], 3))
            imagined = e["imagination"]["imagined_success_rate"] * 12  # 3 starts x 4 repeats
            assert e["imagination"]["repeats"] == 4 and imagined == pytest.approx(round(imagined))
        assert (work / f"data/policy/{key}/finetuned.pt").exists()
    gate = json.loads((work / "data/metrics/gate.json").read_text())
    assert gate["pooled"]["skills"] == 2 and gate["pooled"]["pairs"] == 2  # 2 skills x 1 seed, base vs noisy
    assert set(gate["per_run"]) == {f"{s}/seed0" for s in TINY["demos"]["skills"]}
    diagnosed = json.loads((work / "data/metrics/gate/turn_on_led/seed0.json").read_text())
    assert diagnosed["real"]["episodes"] == 3 and diagnosed["start_seeds"] == [5000, 5002]  # validation starts
    assert diagnosed["chunks"]["chunks"] > 0 and set(diagnosed["policies"]) == {"base", "noise0.3"}
    summary = json.loads((work / "data/report/summary.json").read_text())
    assert set(summary["skills"]) == set(TINY["demos"]["skills"])
    assert {"mean_base", "mean_finetuned"} <= set(summary) and "mean_difference_seed_sd" not in summary  # one seed
    for skill, row in summary["skills"].items():
        assert row["seeds"] == [0] and row["base"]["episodes"] == 3
        assert set(row["by_seed"]) == {"0"} and "seed_sd" not in row["difference"]  # a spread needs two seeds
    online = summary["skills"]["turn_on_led"]
    assert len(online["online_steps_to_match"]) == 1 and all(v > 0 for v in online["online_env_steps"])
    online_eval = json.loads((work / "data/metrics/finetune/turn_on_led/online-seed0.json").read_text())["evaluation"]
    assert online_eval["episodes"] == 3 and online_eval["start_seeds"] == evaluation["start_seeds"]  # evaluate's starts
    assert online["online_success_rate"] == online_eval["successes"] / 3
    assert online["online_evaluated_seeds"] == 1
    assert "| open_drawer |" in (work / "data/report/summary.md").read_text()
    instructions = np.load(work / "data/language/instructions.npz")
    assert set(instructions["skill"]) == set(TINY["demos"]["skills"]) and instructions["tokens"].shape[2] == 384
    language = json.loads((work / "data/metrics/language/eval.json").read_text())
    assert set(language["models"]) == {"planner", "policy", "finetuned", "gaussian"}
    tuned = json.loads((work / "data/metrics/language/finetune.json").read_text())
    assert tuned["env_steps"] == 0 and tuned["envs_per_skill"] == 2 and len(tuned["history"]) == 2
    assert language["start_seeds"] == evaluation["start_seeds"]
    for block in language["models"].values():
        assert set(block["skills"]) == set(TINY["demos"]["skills"])
        assert all(block["skills"][s][split]["episodes"] == 3 for s in block["skills"] for split in ("train", "heldout"))
        assert all(block["chains"][split]["chains"] == 2 for split in ("train", "heldout"))
    assert "LAD planner, training phrasings" in (work / "data/report/language.md").read_text()
    assert "LAD planner" not in (work / "data/report/summary.md").read_text()  # the default report has none
    assert (work / "data/plots/report_language_chains.png").stat().st_size > 1000
    ran = re.findall(r"Running stage '([^']+)'", done["language"].stdout)
    assert ran[0] == "env_info" and sorted(ran[1:]) == [  # nothing of the default pipeline but the fingerprint
        f"language/dvc.yaml:{s}" for s in ("embed_instructions", "evaluate_language", "finetune_language",
                                           "report_language", "train_language_gaussian", "train_language_policy",
                                           "train_planner")], ran

    second = done["second"]
    # env_info fingerprints the env every time (always_changed); its unchanged data/env.json re-runs nothing
    assert re.findall(r"Running stage '([^']+)'", second.stdout) == ["env_info"]
    assert "Stage 'collect_play' didn't change, skipping" in second.stdout

    import mlflow

    client = mlflow.MlflowClient(tracking_uri=env["MLFLOW_TRACKING_URI"])
    experiment = client.get_experiment_by_name("diwa")
    runs = client.search_runs([experiment.experiment_id], "tags.`diwa.pipeline_run_id` = 'tiny-e2e'")
    names = {r.info.run_name for r in runs}
    assert {"collect_demos@open_drawer", "collect_demos@turn_on_led", "collect_play", "train_world_model",
            "encode_demos@open_drawer", "encode_demos@turn_on_led", "encode_play", "train_classifier@open_drawer",
            "pretrain_policy@turn_on_led-0", "finetune@open_drawer-0", "evaluate@turn_on_led-0", "report",
            "train_dynamics", "diagnose_imagination@open_drawer-0", "gate"} <= names
    eval_run = next(r for r in runs if r.info.run_name == "evaluate@turn_on_led-0")
    rollouts = {a.path for a in client.list_artifacts(eval_run.info.run_id, "rollouts")}
    assert {"rollouts/base_0.png", "rollouts/base_0.mp4", "rollouts/finetuned_0.mp4"} <= rollouts  # strips and videos
    play_run = next(r for r in runs if r.info.run_name == "collect_play")
    assert play_run.data.metrics["frames"] == 180 and play_run.data.params["play.episodes"] == "3"

    # a user's instruction to the tiny planner (`diwa instruct`, in-process): the skill it asks for and its episode,
    # or for a request the planner never learnt one error line
    from diwa.cli import main as diwa

    capsys.readouterr()
    diwa(["instruct", "please open up that drawer", "--episodes", "1", "--start-seed", "5000",
          "--params", str(work / "params.yaml")])
    out = capsys.readouterr().out
    assert "'please open up that drawer' -> open_drawer (closest known instruction" in out, out
    assert re.search(r"seed 5000: (success|failure) in \d+ steps", out) and re.search(r"success [01]/1 = ", out), out
    with pytest.raises(SystemExit) as refused:
        diwa(["instruct", "what is the weather today", "--params", str(work / "params.yaml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert refused.value.code == 2 and len(err) == 1 and "matches none of the planner's skills" in err[0], err
