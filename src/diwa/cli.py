"""The `diwa` command (also `python -m diwa`): small tools around the pipeline.

  diwa experts --episodes N [--json]   success table of each skill's scripted expert
  diwa inspect FILE                    validate an HDF5 dataset and summarise it
  diwa compare [--sort METRIC]         table of pipeline runs from MLflow (--json, --csv)

Running the pipeline is the checkout's `pipelines` package, from the repository root:
`python -m pipelines.flow` runs it once, `python -m pipelines.schedule` serves it on a schedule.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

from diwa.errors import DiwaError


def _env_and_demos(params_path: str, overrides: Sequence[str]):
    from diwa.config import EnvConfig, load_stage_params

    if Path(params_path).exists():
        params = load_stage_params(params_path, ["env", "demos"], overrides)
        return params.env, params.demos, params.seed
    return EnvConfig(), None, 0


def cmd_experts(args: argparse.Namespace) -> None:
    """Run each skill's scripted expert from random precondition starts and print success rates."""
    from rich.console import Console
    from rich.table import Table

    from diwa.data.collect import expert_success_rates
    from diwa.envs import check_skills, get_env_spec
    from diwa.errors import ConfigError

    for flag, value in (("--noise", args.noise), ("--seed", args.seed)):
        if value is not None and value < 0:
            raise ConfigError(f"{flag}: must be >= 0, got {value}")
    env_cfg, demos_cfg, seed = _env_and_demos(args.params, args.overrides)
    spec = get_env_spec(env_cfg.name)
    skills = args.skills or list(spec.skills)
    check_skills(spec, skills, key="--skills")
    noise = args.noise if args.noise is not None else (demos_cfg.expert_noise if demos_cfg else 0.1)
    max_steps = demos_cfg.max_steps if demos_cfg else 72
    env = spec.make_env(obs_keys=[k for k in env_cfg.obs_keys if not k.startswith("rgb_")] or ["proprio"],
                        image_size=env_cfg.image_size, frame_skip=env_cfg.frame_skip)
    console = Console(stderr=True)
    with console.status("running experts") as status:
        done = {"n": 0}

        def tick(skill: str, ok: bool) -> None:
            done["n"] += 1
            status.update(f"running experts: {skill} ({done['n']}/{len(skills) * args.episodes})")

        rates = expert_success_rates(spec, env, skills, episodes=args.episodes, max_steps=max_steps,
                                     seed=args.seed if args.seed is not None else seed, noise=noise, on_episode=tick)
    table = Table(title=f"scripted experts: {args.episodes} episodes each, noise {noise}, <= {max_steps} steps")
    table.add_column("skill")
    table.add_column("success", justify="right")
    for skill, rate in rates.items():
        table.add_row(skill, f"{rate:.2f}")
    Console().print(table)
    if args.json:
        print(json.dumps(rates))


def cmd_inspect(args: argparse.Namespace) -> None:
    """Validate an HDF5 dataset against the schema (every episode's values too) and print its summary."""
    from diwa.data.hdf5 import EpisodeReader

    with EpisodeReader(args.file, kind=args.kind) as reader:
        first = None
        for ep in reader:  # reading an episode checks its values; the first problem raises DataError
            first = ep if first is None else first
        print(f"{args.file}: {reader.attrs.get('kind')} data of env {reader.attrs.get('env_name')!r}"
              f"{' skill ' + repr(reader.attrs['skill']) if reader.attrs.get('skill') else ''}, "
              f"schema v{reader.attrs.get('schema_version')}")
        if first is None:
            print("  episodes 0, frames 0 (the file holds no episodes)")
            return
        print(f"  episodes {reader.num_episodes}, frames {reader.total_frames}, actions {first.actions.shape[1:]}, "
              f"states {first.states.shape[1:]}")
        for key, value in first.obs.items():
            print(f"  obs/{key}: {value.shape[1:]} {value.dtype}")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `diwa` and its subcommands."""
    parser = argparse.ArgumentParser(prog="diwa", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("experts", help=cmd_experts.__doc__)
    p.add_argument("--episodes", type=int, default=20, help="episodes per skill (default 20)")
    p.add_argument("--skills", nargs="*", help="skills to run (default: all of the env's skills)")
    p.add_argument("--noise", type=float, help="action noise std (default: demos.expert_noise)")
    p.add_argument("--seed", type=int, help="seed (default: params seed)")
    p.add_argument("--json", action="store_true", help="end with one JSON line {skill: success_rate}")
    p.add_argument("--params", default="params.yaml", help="params file for env settings (default params.yaml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.set_defaults(func=cmd_experts)
    p = sub.add_parser("inspect", help=cmd_inspect.__doc__)
    p.add_argument("file", help="an HDF5 file written by collect_play, collect_demos, encode_play or encode_demos")
    p.add_argument("--kind", choices=["play", "demos", "latents"], help="fail unless the file is of this kind")
    p.set_defaults(func=cmd_inspect)
    from diwa.cli_orchestration import add_subcommands

    add_subcommands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point: parse, dispatch, and turn user errors into one line and exit code 2."""
    args = build_parser().parse_args(argv)
    if getattr(args, "episodes", 1) < 1:
        print("error: --episodes: must be at least 1", file=sys.stderr)
        sys.exit(2)
    try:
        args.func(args)
    except DiwaError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
