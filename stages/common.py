"""What every stage shares: argument parsing, repo paths, one-line errors, atomic JSON, progress."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from diwa.atomic_files import replaced_atomically
from diwa.errors import ConfigError, DataError, DiwaError



def repo_root() -> Path:
    """The repository root: DVC_ROOT inside `dvc repro`, else the folder above stages/."""
    return Path(os.environ.get("DVC_ROOT") or Path(__file__).resolve().parents[1])


def parse_args(description: str, argv: Sequence[str] | None = None,
               add_arguments: Callable[[argparse.ArgumentParser], None] | None = None) -> argparse.Namespace:
    """Common flags (--params FILE, --set key=value ...) plus the stage's own."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--params", default=str(repo_root() / "params.yaml"), help="params file (default: params.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a param, e.g. --set demos.episodes=5 (repeatable)")
    if add_arguments is not None:
        add_arguments(parser)
    if os.environ.get("DIWA_TORCH_THREADS"):  # e.g. 1 per stage when a flow runs stages in parallel
        import torch

        torch.set_num_threads(int(os.environ["DIWA_TORCH_THREADS"]))
    return parser.parse_args(argv)


PROFILE_ENV = "DIWA_PROFILE"  # a folder: each stage run writes <stage>[@<skill>].prof (cProfile) and .json there


def _profile_name(main: Callable[..., None], argv: Sequence[str]) -> str:
    module = main.__module__
    if module == "__main__":  # `python -m stages.X`: the module's own name is on its spec
        spec = getattr(sys.modules["__main__"], "__spec__", None)
        module = spec.name if spec is not None else Path(sys.argv[0]).stem
    stage = module.rsplit(".", 1)[-1]
    args = list(argv)
    if "--skill" in args[:-1]:
        stage += "@" + args[args.index("--skill") + 1]
    return stage


def _run_profiled(main: Callable[[Sequence[str] | None], None], argv: Sequence[str] | None, folder: Path) -> None:
    """Run `main` under cProfile; write its stats and the process's start-up time (imports) beside them."""
    import cProfile

    import psutil

    startup_s = time.time() - psutil.Process().create_time()  # interpreter start and imports, before main
    name = _profile_name(main, sys.argv[1:] if argv is None else argv)
    folder.mkdir(parents=True, exist_ok=True)
    profiler = cProfile.Profile()
    started = time.perf_counter()
    try:
        profiler.runcall(main, argv)
    finally:
        profiler.dump_stats(folder / f"{name}.prof")
        write_json(folder / f"{name}.json", {"stage": name, "startup_s": startup_s,
                                             "main_s": time.perf_counter() - started})


def run_main(main: Callable[[Sequence[str] | None], None], argv: Sequence[str] | None = None) -> None:
    """Run a stage (under cProfile if $DIWA_PROFILE names a folder); a DiwaError becomes one 'error:' line, exit 2."""
    try:
        if os.environ.get(PROFILE_ENV):
            _run_profiled(main, argv, Path(os.environ[PROFILE_ENV]))
        else:
            main(argv)
    except DiwaError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        sys.exit(130)


def make_env(spec: Any, env_cfg: Any, **kwargs: Any) -> Any:
    """The registered env as params.env configures it; picks a rendering backend only for rgb_* keys."""
    if any(k.startswith("rgb_") for k in env_cfg.obs_keys):
        from diwa.envs.rendering import select_backend

        select_backend(env_cfg.render_backend)
    return spec.make_env(obs_keys=env_cfg.obs_keys, image_size=env_cfg.image_size, **env_cfg.options, **kwargs)


def read_metrics(root: Path, rel: str, stage: str) -> dict[str, Any] | None:
    """A metrics JSON (None when absent); a one-line DataError naming the stage to re-run when it is unreadable."""
    path = root / rel
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise DataError(f"{rel}: not valid JSON (empty or cut short); re-run stage {stage}") from None
    if not isinstance(data, dict):
        raise DataError(f"{rel}: not a JSON object; re-run stage {stage}")
    return data


def require_keys(data: dict[str, Any], keys: Sequence[str], rel: str, stage: str) -> dict[str, Any]:
    """`data` itself, after checking it has every dotted key (a one-line DataError naming the first one missing)."""
    for key in keys:
        node: Any = data
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                raise DataError(f"{rel}: incomplete, no {key!r}; re-run stage {stage}")
            node = node[part]
    return data


def write_text(path: Path, text: str) -> None:
    """Write a text file atomically (temporary file, then rename)."""
    with replaced_atomically(path) as tmp:
        tmp.write_text(text)


def write_json(path: Path, obj: Any) -> None:
    """Write JSON atomically (temporary file, then rename)."""
    write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def skill_argument(what: str, seeded: bool = False) -> Callable[[argparse.ArgumentParser], None]:
    """An `add_arguments` hook for parse_args: the required `--skill NAME` of a per-skill stage
    (and, if `seeded`, `--seed N`, one of the `seeds` the policy stages fan out over)."""

    def add(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--skill", required=True, help=what)
        if seeded:
            parser.add_argument("--seed", type=int, default=None,
                                help="the seed of this run (default: the first of params `seeds`)")

    return add


def seeded_params(params: Any, seed: int | None) -> Any:
    """The stage's params with `seed` set to this run's seed (the first of `seeds` when not given)."""
    if seed is not None and seed < 0:
        raise ConfigError(f"--seed: must be >= 0, got {seed} (params seeds: {params.seeds})")
    return params.model_copy(update={"seed": params.seeds[0] if seed is None else seed})


def skill_spec(env_name: str, skill: str) -> Any:
    """The registered env's spec, after checking that it defines `skill` (a one-line error otherwise)."""
    from diwa.envs import check_skills, get_env_spec

    spec = get_env_spec(env_name)
    check_skills(spec, [skill])
    return spec


def skill_imagination(cfg: Any, model: Any, spec: Any, skill: str, policy: Any, root: Path,
                      dynamics_path: str | None = None) -> Any:
    """The `imagination` params' imagination of `skill` for `policy`, from this repo's classifier, demos and dynamics
    files (`dynamics_path`: another dynamics file, e.g. a candidate a bench screen scores)."""
    from diwa import paths
    from diwa.envs import oracle_keys
    from diwa.imagination import build_imagination

    return build_imagination(cfg, model, success=spec.skills[skill].success,
                             classifier_path=str(root / paths.classifier(skill)),
                             dynamics_path=dynamics_path or str(root / paths.DYNAMICS), execute=policy.cfg.execute,
                             obs_horizon=policy.cfg.obs_horizon, device=policy.device,
                             success_positions=demo_success_positions(cfg, root, skill),
                             oracle_keys=oracle_keys(spec))


def demo_success_positions(cfg: Any, root: Path, skill: str) -> Any:
    """Where the skill's demos succeeded, end-effector xyz (M, 3), when imagination.support_radius asks for it
    (state dynamics only: the RSSM prior imagines no end-effector position)."""
    if cfg.support_radius is None or cfg.dynamics != "state":
        return None
    from diwa import paths
    from diwa.data.hdf5 import EpisodeReader
    from diwa.imagination.support import success_positions

    with EpisodeReader(root / paths.demos(skill), kind="demos", required_obs=[cfg.support_key], skill=skill) as reader:
        episodes = list(reader)  # a demos file holds per-frame success
    return success_positions([ep.obs for ep in episodes], [ep.success for ep in episodes], cfg.support_key)


def feature_reward(cfg: Any, imagination: Any, spec: Any, skill: str, root: Path, device: Any) -> Any:
    """The imagination's reward on features (B, D): its own, or where it reads imagined states (decoded_oracle on
    state dynamics) the one `build_reward` makes for features; what the checks on real filtered frames use."""
    if imagination.reward_fn is not None:
        return imagination.reward_fn
    from diwa import paths
    from diwa.envs import oracle_keys
    from diwa.imagination import build_reward

    return build_reward(cfg.reward, imagination.model, spec.skills[skill].success,
                        str(root / paths.classifier(skill)), device, oracle_keys(spec))


def save_figure(fig: Any, path: Path) -> None:
    """Save a matplotlib figure atomically as PNG and close it."""
    import matplotlib.pyplot as plt

    with replaced_atomically(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)


class _LineProgress:
    """Progress for logs (stderr not a terminal): one line per 10% of each task, with elapsed and ETA."""

    def __init__(self) -> None:
        self.tasks: dict[int, dict[str, Any]] = {}

    def __enter__(self) -> _LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def add_task(self, description: str, total: int, completed: int = 0) -> int:
        self.tasks[len(self.tasks)] = {"name": description, "total": max(total, 1), "done": completed,
                                       "start": time.monotonic(), "first": completed, "shown": -1}
        return len(self.tasks) - 1

    def advance(self, task_id: int, amount: int = 1) -> None:
        task = self.tasks[task_id]
        task["done"] += amount
        tenth = 10 * task["done"] // task["total"]
        if tenth > task["shown"]:
            task["shown"] = tenth
            elapsed = time.monotonic() - task["start"]
            rate = (task["done"] - task["first"]) / max(elapsed, 1e-9)
            eta = (task["total"] - task["done"]) / rate if rate > 0 else float("nan")
            print(f"{task['name']}: {task['done']}/{task['total']} ({10 * tenth}%), "
                  f"{elapsed:.0f}s elapsed, ~{eta:.0f}s left", file=sys.stderr, flush=True)


def progress() -> Progress | _LineProgress:
    """A rich progress bar on a terminal; periodic plain lines in logs (dvc repro, CI, Prefect)."""
    if not sys.stderr.isatty():
        return _LineProgress()
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TimeRemainingColumn(), transient=False)


def save_torch(obj: Any, path: Path) -> None:
    """torch.save atomically (temporary file, then rename)."""
    import torch

    with replaced_atomically(path) as tmp:
        torch.save(obj, tmp)
