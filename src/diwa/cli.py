"""The `diwa` command (also `python -m diwa`): small tools around the pipeline.

  diwa experts --episodes N [--json]   success table of each skill's scripted expert
  diwa inspect FILE                    validate an HDF5 dataset and summarise it
  diwa check-env [NAME]                check an environment against its EnvSpec and the env contract
  diwa compare [--sort METRIC]         table of pipeline runs from MLflow (--json, --csv)
  diwa rollout --policy PATH --skill S
               [--video OUT.gif]       watch a policy in the simulator: success per episode, a two-camera video
  diwa instruct "open the drawer"      the language planner on an instruction: its skill, success, a video

Running the pipeline is the checkout's `pipelines` package, from the repository root:
`python -m pipelines.flow` runs it once, `python -m pipelines.schedule` serves it on a schedule.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Sequence

from diwa.errors import DiwaError

RECORD_AT_MOST = 10  # episodes `diwa rollout` puts in its video unless --record says otherwise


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
                        image_size=env_cfg.image_size, **env_cfg.options)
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


def cmd_check_env(args: argparse.Namespace) -> None:
    """Build an env and check it against its EnvSpec and the contract: one PASS/FAIL line per check, exit 1 on a FAIL."""
    import yaml

    from diwa.config import EnvConfig, format_validation_error, load_stage_params
    from diwa.envs import get_env_spec
    from diwa.envs.check import CheckSettings, check_env
    from diwa.errors import ConfigError

    for flag, value, low in (("--episodes", args.episodes, 1), ("--max-steps", args.max_steps, 1),
                             ("--replay-steps", args.replay_steps, 1), ("--seed", args.seed, 0),
                             ("--noise", args.noise, 0)):
        if value is not None and value < low:
            raise ConfigError(f"{flag}: must be >= {low}, got {value}")
    if not 0.0 <= args.threshold <= 1.0:
        raise ConfigError(f"--threshold: must be in [0, 1], got {args.threshold}")
    env_cfg, demos_cfg = EnvConfig(), None
    if Path(args.params).exists() and (args.name is None or args.name == _params_env_name(args.params)):
        params = load_stage_params(args.params, ["env", "demos"], args.overrides)  # its env.options, checked
        env_cfg, demos_cfg = params.env, params.demos
    name = args.name or env_cfg.name
    if args.render:  # before an env module imports MuJoCo (it reads MUJOCO_GL once)
        from diwa.envs.rendering import select_backend

        select_backend(env_cfg.render_backend)
    spec = get_env_spec(name)
    options = dict(env_cfg.options) if name == env_cfg.name else {}
    for item in args.options:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--option {item!r}: expected KEY=VALUE")
        options[key] = yaml.safe_load(raw)
    if spec.env_options is not None:
        from pydantic import ValidationError

        try:
            options = spec.env_options.model_validate(options).model_dump(mode="json")
        except ValidationError as e:
            raise ConfigError(format_validation_error(e, "--option", spec.env_options)) from None
    settings = CheckSettings(
        skills=args.skills, episodes=args.episodes,
        max_steps=args.max_steps or (demos_cfg.max_steps if demos_cfg else 72),
        expert_threshold=args.threshold, replay_steps=args.replay_steps, seed=args.seed,
        noise=args.noise if args.noise is not None else (demos_cfg.expert_noise if demos_cfg else 0.0),
        image_size=env_cfg.image_size, render=args.render, options=options)
    print(f"check-env {name} (spec {spec.name!r}): skills {', '.join(args.skills or spec.skills)}", flush=True)
    failed = 0
    for result in check_env(spec, settings):
        print(result.line(), flush=True)
        failed += not result.ok
    print(f"FAILED: {failed} check(s)" if failed else "OK: every check passed")
    if failed:
        sys.exit(1)


def _params_env_name(path: str) -> str | None:
    """params.yaml's env.name as written (None if unreadable), without validating anything."""
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError):
        return None
    env = data.get("env") if isinstance(data, dict) else None
    return env.get("name", "playtable") if isinstance(env, dict) else "playtable"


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


def _check_watch_arguments(args: argparse.Namespace) -> None:
    """A ConfigError for a negative --start-seed or --record, a --scale below 1 or a --fps not above 0."""
    from diwa.errors import ConfigError

    for flag, value, low in (("--start-seed", args.start_seed, 0), ("--record", args.record, 0),
                             ("--scale", args.scale, 1)):
        if value is not None and value < low:
            raise ConfigError(f"{flag}: must be >= {low}, got {value}")
    if args.fps <= 0:
        raise ConfigError(f"--fps: must be positive, got {args.fps}")


def cmd_rollout(args: argparse.Namespace) -> None:
    """Run a policy in the real simulator: success per episode, its Wilson interval, a video of both cameras."""
    import secrets

    from diwa import paths
    from diwa.config import load_stage_params, resolve_device
    from diwa.evaluation import watch
    from diwa.evaluation.video import check_video_path
    from diwa.policy import load_policy
    from diwa.tracking import tracking_uri

    _check_watch_arguments(args)
    video = check_video_path(args.video) if args.video else None
    if args.model:
        watch.parse_model_ref(args.model)  # a malformed reference fails before anything loads
    if os.environ.get("DIWA_TORCH_THREADS"):  # as in the stages
        import torch

        torch.set_num_threads(int(os.environ["DIWA_TORCH_THREADS"]))
    params = load_stage_params(args.params, ["env", "evaluate", "tracking"], args.overrides)
    root = Path(args.params).resolve().parent
    render = video is not None or args.mlflow
    spec = watch.skill_env_spec(params.env, args.skill, render, key="--skill")
    cameras = args.cameras or list(spec.cameras)  # default: every camera the env declares, left to right
    device = resolve_device(params.device, params.matmul_precision)
    if args.model:
        uri = tracking_uri(root, params.tracking.tracking_uri)
        policy, version = watch.load_registered_policy(uri, args.model, device)
        source = f"{args.model} (version {version['version']})"
        if version.get("diwa.skill", args.skill) != args.skill:
            print(f"note: {args.model} was registered for {version['diwa.skill']}, run here on {args.skill}",
                  file=sys.stderr)
    else:
        policy, source = load_policy(args.policy, device), args.policy
    featurizer = watch.load_featurizer(args.world_model or root / paths.WORLD_MODEL, device)
    start = args.start_seed if args.start_seed is not None else secrets.randbelow(1_000_000)
    record = min(RECORD_AT_MOST if args.record is None else args.record, args.episodes) if render else 0
    envs = watch.make_envs(spec, params.env, args.skill, list(featurizer.model.obs_shapes),
                           min(params.evaluate.num_envs, args.episodes))
    if render:
        watch.check_cameras(spec.cameras, cameras, key="--cameras")
    print(f"{source} on {args.skill}: {args.episodes} episode(s) from start seed {start} "
          f"(--start-seed {start} repeats them), at most {params.evaluate.max_steps} steps each", flush=True)
    result = watch.watch_policy(envs, policy, featurizer, skill=args.skill, start_seed=start, episodes=args.episodes,
                                max_steps=params.evaluate.max_steps, cameras=cameras, record=record,
                                known_cameras=spec.cameras)
    run_params = {"policy": source, "skill": args.skill, "start_seed": start, "episodes": args.episodes,
                  "max_steps": params.evaluate.max_steps, "cameras": ",".join(cameras)}
    _report_episodes(args, result, root, params.tracking, args.skill, run_params, cameras, record, video)


def cmd_instruct(args: argparse.Namespace) -> None:
    """Give the language planner an instruction: the skill it asks for, success per episode, optionally a video."""
    import secrets

    import numpy as np
    import torch

    from diwa import paths
    from diwa.config import load_stage_params, resolve_device
    from diwa.errors import ConfigError
    from diwa.evaluation import watch
    from diwa.evaluation.rollout import evaluate_policy
    from diwa.evaluation.video import check_video_path
    from diwa.guards import read_checkpoint
    from diwa.language.encoder import embed, load_encoder
    from diwa.language.flat import InstructionProjection
    from diwa.language.instruct import MIN_SIMILARITY, KnownPhrasings, match_skill, planner_text, read_instruction
    from diwa.language.train import load_planner

    text = read_instruction(args.instruction)
    _check_watch_arguments(args)
    floor = MIN_SIMILARITY if args.min_similarity is None else args.min_similarity
    if not 0.0 <= floor <= 1.0:
        raise ConfigError(f"--min-similarity: a cosine in [0, 1], got {floor}")
    video = check_video_path(args.video) if args.video else None
    if os.environ.get("DIWA_TORCH_THREADS"):  # as in the stages
        torch.set_num_threads(int(os.environ["DIWA_TORCH_THREADS"]))
    params = load_stage_params(args.params, ["env", "evaluate", "language", "tracking"], args.overrides)
    root, cfg = Path(args.params).resolve().parent, params.language
    device = resolve_device(params.device, params.matmul_precision)
    planner_path = Path(args.planner) if args.planner else root / paths.PLANNER
    checkpoint = read_checkpoint(planner_path, made_by="train_planner")
    planner, skills = load_planner(checkpoint, device, made_by="train_planner")
    projection = checkpoint.get("instruction_projection")
    projection = None if projection is None else InstructionProjection.from_state(projection)
    emb = embed(load_encoder(cfg.encoder), [text])  # tokens (1, L, E), pooled (1, E)
    known = KnownPhrasings.load(root / paths.INSTRUCTIONS)
    match = match_skill(emb.pooled[0], known, projection, skills, floor)
    skill = args.skill or match.skill
    if skill not in skills:
        raise ConfigError(f"--skill: the planner knows {', '.join(skills)}, not {skill!r}")
    print(f"{text!r} -> {match.skill} (closest known instruction {match.closest!r}, cosine {match.similarity:.2f})"
          + (f"; run on {skill} (--skill)" if args.skill else ""), flush=True)
    render = video is not None or args.mlflow
    spec = watch.skill_env_spec(params.env, skill, render, key="--skill")
    cameras = args.cameras or list(spec.cameras)
    if render:
        watch.check_cameras(spec.cameras, cameras, key="--cameras")
    featurizer = watch.load_featurizer(args.world_model or root / paths.WORLD_MODEL, device)
    envs = watch.make_envs(spec, params.env, skill, list(featurizer.model.obs_shapes),
                           min(params.evaluate.num_envs, args.episodes))
    watch.check_fits(featurizer, envs[0].action_space.shape[0], reads=checkpoint["feature_dim"],
                     acts=checkpoint["action_dim"], name=f"the planner {planner_path}")
    start = args.start_seed if args.start_seed is not None else secrets.randbelow(1_000_000)
    record = min(RECORD_AT_MOST if args.record is None else args.record, args.episodes) if render else 0
    n = len(envs)
    tokens, mask = planner_text(projection, torch.as_tensor(emb.tokens).repeat(n, 1, 1),
                                torch.as_tensor(emb.mask).repeat(n, 1), np.repeat(emb.pooled, n, 0))
    act = planner.bind(tokens.to(device), mask.to(device), guidance=cfg.guidance, ddim_steps=cfg.ddim_steps)
    print(f"{planner_path} on {skill}: {args.episodes} episode(s) from start seed {start} (--start-seed {start} "
          f"repeats them), at most {params.evaluate.max_steps} steps each", flush=True)
    torch.manual_seed(start)
    result = evaluate_policy(envs, act, featurizer, skill=skill, start_seeds=[start + i for i in range(args.episodes)],
                             max_steps=params.evaluate.max_steps, execute=cfg.execute, render_episodes=record,
                             camera=cameras if render else ())
    run_params = {"instruction": text, "planner": str(planner_path), "skill": skill, "start_seed": start,
                  "episodes": args.episodes, "max_steps": params.evaluate.max_steps, "cameras": ",".join(cameras)}
    _report_episodes(args, result, root, params.tracking, skill, run_params, cameras, record, video)


def _report_episodes(args: argparse.Namespace, result, root: Path, tracking, skill: str, run_params: dict,
                     cameras: list[str], record: int, video: Path | None) -> None:
    """Print each episode and the success rate with its Wilson interval; write --video; with --mlflow log a run
    (its video, a GIF when --video is not given)."""
    import tempfile

    from diwa.evaluation import watch
    from diwa.evaluation.video import write_video
    from diwa.tracking import log_rollout

    for seed, ok, length in zip(result.seeds, result.successes, result.lengths):
        print(f"  seed {seed}: {'success' if ok else 'failure'} in {length} steps")
    summary = result.summary()
    print(f"success {summary['successes']}/{summary['episodes']} = {summary['success_rate']:.2f}, "
          f"95% CI [{summary['ci_low']:.2f}, {summary['ci_high']:.2f}]")
    with tempfile.TemporaryDirectory() as tmp:
        out = video or Path(tmp) / "rollout.gif"  # --mlflow without --video logs a GIF
        if record:
            frames = watch.episodes_video(result, scale=args.scale, pause=max(1, round(args.fps / 2)))  # (T, H, W, 3)
            write_video(frames, out, args.fps)
            if video is not None:
                print(f"video: {video} ({record} episode(s), {len(frames)} frames of {frames.shape[2]}x"
                      f"{frames.shape[1]}, {' | '.join(cameras)})")
        if args.mlflow:
            episodes = {"seeds": result.seeds, "successes": result.successes, "lengths": result.lengths}
            run_id = log_rollout(root, tracking, skill=skill, params=run_params, metrics=summary, episodes=episodes,
                                 files=[out] if record else [])
            print(f"MLflow run {run_id} (rollout@{skill}, experiment {tracking.experiment!r})")


def _add_watch_arguments(p: argparse.ArgumentParser) -> None:
    """The episode, video and world-model flags `rollout` and `instruct` share (checked by _check_watch_arguments)."""
    p.add_argument("--episodes", type=int, default=5, metavar="N", help="episodes to run (default 5)")
    p.add_argument("--start-seed", type=int, metavar="K", help="seed of the first episode, episode i uses K+i "
                   "(default: random, printed)")
    p.add_argument("--video", metavar="OUT", help="write the episodes as a video, OUT.gif or OUT.mp4")
    p.add_argument("--record", type=int, metavar="N", help=f"episodes in the video, the first N (default: all, at most "
                   f"{RECORD_AT_MOST}: a frame at scale 4 is 0.4 MB in memory)")
    p.add_argument("--cameras", nargs="+", metavar="CAMERA", help="cameras side by side in the video, left to right "
                   "(default: every camera the env declares; PlayTable: static_cam gripper_cam)")
    p.add_argument("--scale", type=int, default=4, metavar="N", help="upscale each rendered pixel to NxN in the "
                   "video (default 4)")
    p.add_argument("--fps", type=float, default=25.0, help="video frames per second (default 25, real time)")
    p.add_argument("--world-model", metavar="PATH", help="the world model (default: data/world_model.pt beside "
                   "the params file)")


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
    p = sub.add_parser("check-env", help=cmd_check_env.__doc__, description=cmd_check_env.__doc__)
    p.add_argument("name", nargs="?", help="a registered env or 'package.module:function' (default: params env.name, "
                   "with its env.options)")
    p.add_argument("--skills", nargs="+", help="skills to check (default: all of the env's skills)")
    p.add_argument("--episodes", type=int, default=5, help="expert and random episodes per skill (default 5)")
    p.add_argument("--max-steps", type=int, help="step limit of an episode (default: demos.max_steps, else 72)")
    p.add_argument("--threshold", type=float, default=0.8, help="least success rate of each expert (default 0.8)")
    p.add_argument("--replay-steps", type=int, default=20, help="steps replayed after set_state (default 20)")
    p.add_argument("--seed", type=int, default=0, help="first reset seed (default 0)")
    p.add_argument("--noise", type=float, help="expert action noise (default: demos.expert_noise, else 0)")
    p.add_argument("--option", dest="options", action="append", default=[], metavar="KEY=VALUE",
                   help="an env option for the factory, e.g. --option frame_skip=10 (repeatable)")
    p.add_argument("--render", action="store_true", help="also observe the image keys and render every camera")
    p.add_argument("--params", default="params.yaml", help="params file for env and demos (default params.yaml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.set_defaults(func=cmd_check_env)
    p = sub.add_parser("inspect", help=cmd_inspect.__doc__)
    p.add_argument("file", help="an HDF5 file written by collect_play, collect_demos, encode_play or encode_demos")
    p.add_argument("--kind", choices=["play", "demos", "latents"], help="fail unless the file is of this kind")
    p.set_defaults(func=cmd_inspect)
    p = sub.add_parser("rollout", help=cmd_rollout.__doc__, description=cmd_rollout.__doc__)
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--policy", metavar="PATH", help="a policy checkpoint, e.g. data/policy/open_drawer/seed0/"
                       "finetuned.pt")
    which.add_argument("--model", metavar="NAME@ALIAS", help="a registered policy, e.g. diwa-open_drawer@champion")
    p.add_argument("--skill", required=True, help="the skill whose starts and success the episodes use")
    _add_watch_arguments(p)
    p.add_argument("--mlflow", action="store_true", help="log the outcome and the video to a new MLflow run")
    p.add_argument("--params", default="params.yaml", help="params file for env, evaluate.max_steps, "
                   "evaluate.num_envs, tracking and device (default params.yaml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a param, e.g. --set evaluate.max_steps=40 (repeatable)")
    p.set_defaults(func=cmd_rollout)
    p = sub.add_parser("instruct", help=cmd_instruct.__doc__, description=cmd_instruct.__doc__)
    p.add_argument("instruction", help='what the robot should do, e.g. "open the drawer"')
    p.add_argument("--skill", help="run on this skill's starts and success (default: the skill the instruction asks "
                   "for)")
    _add_watch_arguments(p)
    p.add_argument("--min-similarity", type=float, metavar="COS", help="refuse an instruction farther than this "
                   "cosine from every known phrasing (default: diwa.language.instruct.MIN_SIMILARITY)")
    p.add_argument("--planner", metavar="PATH", help="the planner (default: data/language/planner.pt beside the params "
                   "file)")
    p.add_argument("--params", default="params.yaml", help="params file for env, evaluate, language and device "
                   "(default params.yaml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a param, e.g. --set language.guidance=2 (repeatable)")
    p.add_argument("--mlflow", action="store_true", help="log the outcome and the video to a new MLflow run")
    p.set_defaults(func=cmd_instruct)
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
