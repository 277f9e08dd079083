"""Screen a state-dynamics candidate by the fidelity gate, before anyone fine-tunes with it.

    python -m bench.probes.gate_screen --name wide --set dynamics.hidden=1024 [--skills S ...]
        [--dynamics PATH | --play EXTRA.hdf5 ...] [--json OUT] [--threads N]

It trains the dynamics that params.yaml plus the `--set` overrides ask for (train_dynamics' code, on
play's training episodes), or loads `--dynamics PATH`, then runs the diagnose_imagination stage's
measures with it for every skill (the validation starts, gate.*), and prints the pooled gate row. The
DAG's own files are only read. Not a test.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from bench.probes.common import cell
from diwa.config import load_stage_params
from diwa.evaluation.gate import pooled
from diwa.world_model.dynamics import dynamics_checkpoint
from stages.common import repo_root
from stages.diagnose_imagination import SECTIONS, diagnose_skill
from stages.train_dynamics import fit_dynamics

ROW = ("replay_given_real_failure", "replay_given_real_success", "imagined_given_real_failure",
       "imagined_given_real_success", "ee_error_free_cm", "ee_error_contact_cm", "event_recall", "event_precision",
       "false_events_per_100_chunks", "pairs_agree", "picks_real_best")


def main() -> None:
    """Train (or load) one dynamics candidate and print its gate row, pooled over skills."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--name", required=True, help="the candidate's name in the printed row")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--params", default=str(repo_root() / "params.yaml"))
    parser.add_argument("--skills", nargs="*", default=None, help="default: demos.skills")
    parser.add_argument("--dynamics", default=None, help="a saved dynamics file instead of training one")
    parser.add_argument("--play", nargs="*", default=[], help="extra play files to train on beside data/play.hdf5")
    parser.add_argument("--json", default=None, help="write the per-skill and pooled gate here")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    root = repo_root()
    params = load_stage_params(args.params, [*SECTIONS, "world_model", "dynamics", "policy", "demos"], args.overrides)
    params = params.model_copy(update={"seed": params.seeds[0]})
    clock = time.perf_counter()
    path = args.dynamics
    metrics: dict = {}
    if path is None:
        every = max(1, params.dynamics.steps // 10)

        def on_step(member: int, step: int, loss: float) -> None:  # progress when the output is a log, not a terminal
            if step % every == 0:
                print(f"{args.name}: dynamics member {member} step {step}/{params.dynamics.steps} loss {loss:.4f} "
                      f"({time.perf_counter() - clock:.0f} s)", flush=True)

        model, metrics = fit_dynamics(params, root, on_step=on_step, play=[Path(p) for p in args.play])
        path = str(Path(tempfile.mkdtemp(prefix="gate-screen-")) / "dynamics.pt")
        torch.save(dynamics_checkpoint(model, params.dynamics.keys), path)
        print(f"{args.name}: trained in {metrics['seconds']:.0f} s -> {path}", flush=True)
    skills = {}
    for skill in args.skills or params.demos.skills:
        skills[skill] = diagnose_skill(params, root, skill, path)
        s = skills[skill]
        replay = s["replay"]
        print(f"  {skill:20s} real {s['real']['success_rate']:.2f}  replay P(im|fail) "
              f"{cell(replay['given_real_failure'], 0, 3)}  P(im|ok) {cell(replay['given_real_success'], 0, 3)}  "
              f"pairs {s['ordering']['pairs_agree']}/{s['ordering']['pairs']}", flush=True)
    gate = pooled(skills)
    print(f"{args.name}: " + "  ".join(f"{k} {cell(gate[k], 0, 3)}" for k in ROW)
          + f"  ({time.perf_counter() - clock:.0f} s)")
    if args.json:
        Path(args.json).write_text(json.dumps({"name": args.name, "overrides": args.overrides, "gate": gate,
                                               "skills": skills, "dynamics": metrics.get("forecast")}, indent=2))


if __name__ == "__main__":
    main()
