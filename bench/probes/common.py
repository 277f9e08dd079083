"""What the probes share: validation starts that never touch the evaluation ones, policy paths, number cells, the
base policy's real episodes."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from diwa import paths
from diwa.config import load_stage_params, resolve_device
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import repo_root


def validation_seeds(evaluate: Any, start_seed: int, episodes: int) -> list[int]:
    """Start seeds start_seed + i (i < episodes); exits with one line if they overlap the evaluate stage's starts."""
    first, last = evaluate.start_seed, evaluate.start_seed + evaluate.episodes - 1
    if start_seed <= last and start_seed + episodes - 1 >= first:
        raise SystemExit(f"--start-seed {start_seed}: overlaps the evaluation starts ({first}..{last})")
    return [start_seed + i for i in range(episodes)]


def policy_path(root: Path, name: str, skill: str, seed: int) -> Path:
    """A policy checkpoint: a name in data/policy/<skill>/seed<N>/ (base, finetuned, online) or a path with {skill}."""
    return Path(name.format(skill=skill)) if "{skill}" in name else root / paths.policy(skill, seed, name)


def cell(value: float | None, width: int = 6, digits: int = 2) -> str:
    """A rate right-aligned in `width` characters with `digits` decimals (a count as it is), '—' where undefined."""
    text = "—" if value is None else str(value) if isinstance(value, int) else f"{value:.{digits}f}"
    return f"{text:>{width}s}"


@dataclass
class Probe:
    """What a probe on the validation starts runs with: params, the policy seed, evaluate's settings moved to the
    validation starts, the world model's featurizer and the env settings it observes."""

    params: Any
    root: Path
    seed: int
    seeds: list[int]  # the validation start seeds
    cfg: Any  # EvaluateConfig at the validation starts
    featurizer: Featurizer
    env_cfg: Any


def open_probe(args: Any, starts: int, sections: Sequence[str] = ()) -> Probe:
    """A Probe from the common flags (--params, --start-seed, --episodes, --threads; --seed and --repeats where the
    probe has them), with `starts` validation seeds checked against the evaluation starts; `sections`: params
    sections to load beside env, demos, evaluate and imagination."""
    if args.threads:
        torch.set_num_threads(args.threads)
    params = load_stage_params(args.params, ["env", "demos", "evaluate", "imagination", *sections])
    seed = getattr(args, "seed", None)
    root, seed = repo_root(), params.seeds[0] if seed is None else seed
    seeds = validation_seeds(params.evaluate, args.start_seed, starts)
    update = {"episodes": args.episodes, "start_seed": args.start_seed}
    if getattr(args, "repeats", None) is not None:
        update["imagined_repeats"] = args.repeats
    cfg = params.evaluate.model_copy(update=update)
    device = resolve_device(params.device, params.matmul_precision)
    model, _ = load_world_model(str(root / paths.WORLD_MODEL), device)
    env_cfg = params.env.model_copy(update={"obs_keys": list(model.obs_shapes)})
    return Probe(params, root, seed, seeds, cfg, Featurizer(model, device), env_cfg)


def base_episodes(probe: Probe, skill: str) -> tuple[Any, Any, Any]:
    """The probe seed's base policy of `skill` for real from every validation start, torch seeded by the probe's
    seed (as the gate runs it): (the env spec, the policy, its EvalResult)."""
    from diwa.evaluation.rollout import evaluate_policy, numpy_act
    from diwa.policy import load_policy
    from stages.common import make_env, skill_spec

    params, featurizer = probe.params, probe.featurizer
    spec = skill_spec(params.env.name, skill)
    envs = [make_env(spec, probe.env_cfg, skill=skill) for _ in range(params.evaluate.num_envs)]
    policy = load_policy(str(probe.root / paths.policy(skill, probe.seed, "base")), featurizer.device,
                         made_by="pretrain_policy")
    torch.manual_seed(probe.seed)
    result = evaluate_policy(envs, numpy_act(policy.act_batch, featurizer.device), featurizer, skill=skill,
                             start_seeds=probe.seeds, max_steps=params.evaluate.max_steps, execute=policy.cfg.execute)
    return spec, policy, result
