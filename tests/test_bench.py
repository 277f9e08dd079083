"""bench/: every benchmark and probe parses its flags; the probes' shared helpers; imagination_fidelity end to end
at a tiny scale (untrained models, the RSSM prior with the decoded-scene oracle, so no trained artifacts)."""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from bench.probes.common import cell, policy_path, validation_seeds
from diwa.config import EvaluateConfig, PolicyConfig, WorldModelConfig, load_stage_params
from diwa.envs import get_env_spec
from diwa.envs.playtable import PlayTableEnv
from diwa.policy import build_policy
from diwa.policy.train import policy_checkpoint
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import build_world_model

REPO = Path(__file__).resolve().parents[1]
MODULES = ["bench.collect", "bench.world_model", "bench.policy", "bench.imagination",
           "bench.probes.validation_starts", "bench.probes.selection", "bench.probes.dynamics_probe",
           "bench.probes.dynamics_replay", "bench.probes.imagination_fidelity",
           "bench.probes.policy_matrix", "bench.probes.contact", "bench.probes.completion",
           "bench.probes.language_outcomes", "bench.probes.imagined_outcome", "bench.dag_profile"]


@pytest.mark.parametrize("module", MODULES)
def test_every_benchmark_and_probe_parses_help(module: str, monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setattr(sys, "argv", [module, "--help"])
    with pytest.raises(SystemExit) as exit_:
        importlib.import_module(module).main()
    assert exit_.value.code == 0 and "usage:" in capsys.readouterr().out


def test_validation_seeds_refuse_the_evaluation_starts() -> None:
    evaluate = EvaluateConfig(start_seed=1000, episodes=50)
    assert validation_seeds(evaluate, 5000, 3) == [5000, 5001, 5002]
    assert validation_seeds(evaluate, 950, 50) == list(range(950, 1000))  # ends just before 1000
    for start, n in ((1049, 1), (990, 11), (0, 2000)):
        with pytest.raises(SystemExit, match="overlaps the evaluation starts"):
            validation_seeds(evaluate, start, n)


def test_policy_path_and_cell() -> None:
    assert policy_path(Path("/r"), "base", "open_drawer", 2) == Path("/r/data/policy/open_drawer/seed2/base.pt")
    assert policy_path(Path("/r"), "/x/{skill}/online.pt", "open_drawer", 2) == Path("/x/open_drawer/online.pt")
    assert cell(None) == "     —" and cell(0.5, 0) == "0.50"


def test_imagination_fidelity_probes_a_tiny_skill(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from bench.probes.imagination_fidelity import Skill, probe_skill

    torch.manual_seed(0)
    model = build_world_model({"proprio": (8,), "scene": (6,)}, 7, WorldModelConfig(deter=8, stoch=2, classes=2,
                                                                                      hidden=16))
    featurizer = Featurizer(model)
    cfg = PolicyConfig(backbone="mlp", hidden=[16, 16], denoising_steps=3, chunk=2, execute=2, time_dim=8)
    policy = build_policy(cfg, featurizer.feat_dim, 7, seed=0)
    torch.save(policy_checkpoint(policy, cfg, featurizer.feat_dim, 7), tmp_path / "open_drawer.pt")
    params = load_stage_params(REPO / "params.yaml", ["env", "demos", "evaluate", "imagination"],
                               ["imagination.dynamics=rssm", "imagination.reward=decoded_oracle"])
    evaluate = params.evaluate.model_copy(update={"episodes": 2, "start_seed": 5000, "max_steps": 6,
                                                  "imagined_repeats": 2})
    envs = [PlayTableEnv(obs_keys=("proprio", "scene"), skill="open_drawer") for _ in range(2)]
    skill = Skill("open_drawer", get_env_spec("playtable"), envs, featurizer, params, evaluate, 0, tmp_path)
    args = argparse.Namespace(noise=[0.3], branch_noise=0.3, follow_chunks=1)
    out = probe_skill(skill, [str(tmp_path / "{skill}.pt")], args, [5000])
    row = out["policies"][str(tmp_path / "{skill}.pt")]
    assert set(row) == {"real", "imagined", "replay", "filtered"} and row["real"]["episodes"] == 2
    assert row["imagined"]["repeats"] == 2 and row["filtered"]["repeats"] == 1
    assert [level["noise"] for level in out["sensitivity"]] == [0.3]
    assert out["branching"]["points"] >= 1 and out["branching"]["episodes"] == 1
    printed = capsys.readouterr().out
    assert "== open_drawer" in printed and "action noise 0.3" in printed and "branched" in printed


def test_dag_profile_sorts_profiled_time_into_torch_mujoco_and_python(tmp_path: Path) -> None:
    import cProfile
    import json

    import mujoco

    from bench.dag_profile import category, read_profiles, render, summarise

    assert category("~", "<built-in method torch._C._nn.linear>") == "torch"
    assert category("~", "<built-in function mj_step>") == "mujoco"
    assert category("/x/site-packages/h5py/_hl/dataset.py", "__getitem__") == "io"
    assert category("/x/site-packages/mlflow/tracking/client.py", "log_batch") == "tracking"
    assert category("/work/src/diwa/rl/ppo.py", "update") == "python"
    assert category("~", "<built-in method marshal.loads>") == "imports"

    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><body><freejoint/><geom size='.1'/></body>"
                                           "</worldbody></mujoco>")
    data = mujoco.MjData(model)

    def work() -> None:
        a = torch.randn(256, 256)
        for _ in range(200):
            a = torch.tanh(a @ a) * 0.5
        for _ in range(2000):
            mujoco.mj_step(model, data)
        sum(i * i for i in range(200_000))

    import time

    profiler = cProfile.Profile()
    started = time.perf_counter()
    profiler.runcall(work)
    main_s = time.perf_counter() - started
    profiler.dump_stats(tmp_path / "finetune@a.prof")
    (tmp_path / "finetune@a.json").write_text(json.dumps({"stage": "finetune@a", "startup_s": 0.5, "main_s": main_s}))
    shares = read_profiles(tmp_path)["finetune@a"]
    assert shares["torch"] > 0.01 and shares["mujoco"] > 0.001 and shares["python"] > 0.01
    row = summarise({"finetune@a": {"wall_s": 3.0, "cpu_s": 2.5, "command_s": 2.0}}, {"finetune@a": shares})[0]
    assert row["outside_s"] == 1.0 and row["startup"] == 0.5 / (0.5 + main_s)
    assert "| finetune | 1 | 3 |" in render([row], markdown=True)
    assert abs(sum(row[c] for c in ("startup", "imports", "torch", "mujoco", "io", "tracking", "python")) - 1) < 0.3


def test_dag_profile_replays_stage_times_under_both_schedules() -> None:
    from bench.dag_profile import simulate
    from pipelines.dag import DagStage

    dag = [DagStage("a", "x"), DagStage("quick", "x"), DagStage("b", "x", upstream=("a",)), DagStage("long", "x"),
           DagStage("c", "x", upstream=("long",))]
    seconds = {"a": 10, "quick": 1, "b": 10, "long": 30, "c": 30}
    # dvc.yaml order: a | quick, then b waits on a (10-20), long 10-40, c 40-70; critical path first: long, c end at 60
    assert simulate(dag, seconds, 2, fifo=True) == 70 and simulate(dag, seconds, 2, fifo=False) == 60
    assert simulate(dag, seconds, 1, fifo=True) == simulate(dag, seconds, 1, fifo=False) == 81


def test_a_profiled_stage_is_named_by_its_module_and_skill(tmp_path: Path) -> None:
    """`DIWA_PROFILE=dir python -m stages.X --skill S` writes dir/X@S.prof, not __main__@S.prof."""
    import subprocess

    script = ("import sys\nfrom stages.common import run_main\n"
              "def main(argv=None):\n    pass\n"
              "if __name__ == '__main__':\n    run_main(main)\n")
    pkg = tmp_path / "stages_probe"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "toy_stage.py").write_text(script)
    env = dict(os.environ, DIWA_PROFILE=str(tmp_path / "prof"),
               PYTHONPATH=os.pathsep.join([str(tmp_path), str(REPO), os.environ.get("PYTHONPATH", "")]))
    subprocess.run([sys.executable, "-m", "stages_probe.toy_stage", "--skill", "open_drawer"], env=env, check=True,
                   cwd=tmp_path)
    assert sorted(p.name for p in (tmp_path / "prof").iterdir()) == ["toy_stage@open_drawer.json",
                                                                   "toy_stage@open_drawer.prof"]


def test_imagined_outcome_keeps_the_first_imagined_success_and_scores_separable_labels() -> None:
    """The probe's replay stops at the first chunk whose imagined scene passes the oracle; its AUC reads labels
    that depend on the features and not labels that do not."""
    from bench.probes.imagined_outcome import imagined_success_state, separability

    def dynamics(state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:  # (1, S), (1, T, A) -> (1, T, S)
        return state[:, None] + torch.cumsum(actions[..., :2], 1)

    real = torch.zeros(9, 2)  # (L+1, S): dim 1 is the scene
    actions = np.tile(np.array([[0.0, 0.2]], np.float32), (8, 1))  # the scene moves 0.2 a step
    row = imagined_success_state(dynamics, real, actions, 2, lambda start, now: now[0] - start[0] > 0.5, slice(1, 2))
    np.testing.assert_allclose(row, [0.0, 0.8, 0.0, 0.4, 0.0, 0.0], atol=1e-6)  # 2 chunks: state, change, start
    assert imagined_success_state(dynamics, real, 0 * actions, 2, lambda a, b: bool(b[0] > 0.5), slice(1, 2)) is None
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, 3))
    ok = X[:, 0] + 0.3 * rng.normal(size=200) > -0.5
    assert all(auc > 0.9 for auc, _ in separability(X, ok).values())
    assert all(abs(auc - 0.5) < 0.15 for auc, _ in separability(X, rng.random(200) < 0.7).values())
