"""Stage diagnose_imagination: the fidelity gate of one skill's imagination → data/metrics/gate/<skill>/seed<N>.json.

Before any fine-tuning, the base policy runs `gate.episodes` real episodes from the validation starts
(gate.start_seed + i, never evaluate's starts) and imagination is checked against them:

- chunks: every executed chunk predicted one chunk ahead from its real first state by the state
  dynamics: end-effector error in free space and at contact, scene events real vs imagined
  (diwa.evaluation.fidelity.chunk_fidelity); with `imagination.dynamics: rssm` by the world model's prior
  from the real frame's posterior, the end effector decoded (prior_chunk_fidelity; events only when the
  world model decodes the scene, so none for the vision model);
- replay: each real episode's actions replayed open loop in imagination, P(imagined success | real
  success) and P(imagined success | real failure);
- imagined: the base policy closed loop in imagination from each real first frame, the same two;
- filtered: the reward on the real episodes' own filtered frames (the dynamics taken out);
- ordering: the base and the base with N(0, noise²) action noise per `gate.noise`, real and imagined,
  ranked (pairs in the same order, imagination's pick a real best).

The gate stage pools the skills into data/metrics/gate.json.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from diwa import paths
from diwa.config import load_stage_params, params_hash, resolve_device
from diwa.errors import ConfigError
from diwa.evaluation import evaluate_policy, imagination_calibration
from diwa.evaluation.fidelity import chunk_fidelity, ordering, prior_chunk_fidelity, reward_on_real_frames
from diwa.evaluation.rollout import numpy_act
from diwa.evaluation.sensitivity import with_action_noise
from diwa.policy import load_policy
from diwa.tracking import stage_run
from diwa.world_model.dynamics import load_dynamics, stack_state, state_slices
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import (feature_reward, make_env, parse_args, progress, repo_root, run_main, seeded_params,
                           skill_argument, skill_imagination, skill_spec, write_json)
from stages.evaluate import imagine_from_real_starts

SECTIONS = ["env", "imagination", "evaluate", "gate", "tracking"]


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv, skill_argument("skill to diagnose", seeded=True))
    params = seeded_params(load_stage_params(args.params, SECTIONS, args.overrides), args.seed)
    root = repo_root()
    key = paths.run_key(args.skill, params.seed)
    section = {"seed": params.seed, "gate": params.gate.model_dump(), "imagination": params.imagination.model_dump()}
    with stage_run("diagnose_imagination", repo_root=root, cfg=params.tracking, params=section, skill=args.skill,
                   seed=params.seed, params_hash=params_hash(params, ["env", "imagination", "gate"])) as run:
        metrics = diagnose_skill(params, root, args.skill, str(root / paths.DYNAMICS))
        run.log_metrics(metrics)  # nested blocks as a/b names; lists and strings left out
        write_json(root / paths.metrics("gate", key), metrics)


def diagnose_skill(params: Any, root: Path, skill: str, dynamics_path: str) -> dict[str, Any]:
    """The gate's measures for one skill's base policy (params: the stage's view, `seed` set), with the state
    dynamics at `dynamics_path` (a bench screen passes a candidate's)."""
    try:
        params.gate.check_apart_from(params.evaluate)
    except ValueError as err:
        raise ConfigError(f"gate: {err}") from None
    gate, device = params.gate, resolve_device(params.device, params.matmul_precision)
    spec = skill_spec(params.env.name, skill)
    model, _ = load_world_model(str(root / paths.WORLD_MODEL), device, made_by="train_world_model")
    featurizer = Featurizer(model, device)
    recorded = [k for k in (gate.position_key, gate.scene_key) if k not in model.obs_shapes]  # contact, for the prior
    env_cfg = params.env.model_copy(update={"obs_keys": list(model.obs_shapes) + recorded})
    envs = [make_env(spec, env_cfg, skill=skill) for _ in range(min(params.evaluate.num_envs, gate.episodes))]
    policy = load_policy(str(root / paths.policy(skill, params.seed, "base")), device, made_by="pretrain_policy")
    imagination = skill_imagination(params.imagination, model, spec, skill, policy, root, dynamics_path)
    starts = [gate.start_seed + i for i in range(gate.episodes)]
    max_steps, execute = params.evaluate.max_steps, policy.cfg.execute
    space = envs[0].action_space
    out: dict[str, Any] = {"start_seeds": [starts[0], starts[-1]], "imagination_dynamics": params.imagination.dynamics}
    real_rates, imagined_rates = {}, {}
    clock = time.perf_counter()
    with progress() as bar:
        task = bar.add_task(f"gate {skill}", total=len(gate.noise) + 1)
        for noise in [0.0, *gate.noise]:
            name = "base" if noise == 0.0 else f"noise{noise:g}"
            torch.manual_seed(params.seed)
            act_batch = with_action_noise(policy.act_batch, noise, space.low, space.high) if noise else policy.act_batch
            result = evaluate_policy(envs, numpy_act(act_batch, device), featurizer, skill=skill, start_seeds=starts,
                                     max_steps=max_steps, execute=execute, obs_horizon=policy.cfg.obs_horizon,
                                     extra_keys=recorded)
            torch.manual_seed(params.seed)
            imagined = imagine_from_real_starts(imagination, policy, result, gate.repeats, max_steps, act=act_batch)
            calibration = imagination_calibration(result.successes, imagined.cpu().numpy())
            real_rates[name] = float(np.mean(result.successes))
            imagined_rates[name] = calibration["imagined_success_rate"]
            if noise == 0.0:
                out["real"] = result.summary()
                out["imagined"] = calibration
                replayed = imagine_from_real_starts(imagination, policy, result, 1, max_steps, replay=True)
                out["replay"] = imagination_calibration(result.successes, replayed.cpu().numpy())
                out["filtered"] = reward_on_real_frames(
                    feature_reward(params.imagination, imagination, spec, skill, root, device), result,
                    execute=execute, success_threshold=params.imagination.success_threshold,
                    success_frames=params.imagination.success_frames, device=device)
                out["chunks"] = _chunks(imagination, result, gate, spec, dynamics_path, execute)
            bar.advance(task)
    out["policies"] = {name: {"real": real_rates[name], "imagined": imagined_rates[name]} for name in real_rates}
    out["ordering"] = ordering(real_rates, imagined_rates)
    out["seconds"] = time.perf_counter() - clock
    return out


def _chunks(imagination: Any, result: Any, gate: Any, spec: Any, dynamics_path: str, execute: int) -> dict[str, Any]:
    """chunk_fidelity of the state dynamics on the real episodes, or with the RSSM prior imagining
    prior_chunk_fidelity of chunks of `execute` actions (event sizes from the play range of the state dynamics file
    at `dynamics_path`)."""
    if imagination.dynamics is None:
        dynamics, keys = load_dynamics(dynamics_path, "cpu", made_by="train_dynamics")
        if gate.scene_key not in keys:
            raise ConfigError(f"gate: obs key {gate.scene_key!r} is not in {dynamics_path}'s state {keys} (its "
                              "play range sizes the events)")
        scene = state_slices({k: spec.obs_shapes[k][0] for k in keys}, keys)[gate.scene_key]
        event_size = _event_size(dynamics, scene, gate.event_fraction)
        return prior_chunk_fidelity(imagination.model, result.features, result.observations, result.actions,
                                    chunk=execute, position_key=gate.position_key, scene_key=gate.scene_key,
                                    event_size=event_size, names=_scene_names(spec, gate.scene_key, len(event_size)))
    keys = imagination.state_keys
    for name in (gate.position_key, gate.scene_key):
        if name not in keys:
            raise ConfigError(f"gate: obs key {name!r} is not in the dynamics' state {keys}")
    sizes = {k: imagination.model.obs_shapes[k][0] for k in keys}
    slices = state_slices(sizes, keys)
    position = slice(slices[gate.position_key].start, slices[gate.position_key].start + 3)
    scene = slices[gate.scene_key]
    dynamics = imagination.dynamics
    states = [stack_state(o, keys) for o in result.observations]  # (L+1, S) each
    return chunk_fidelity(dynamics, states, result.actions, position=position, scene=scene,
                          event_size=_event_size(dynamics, scene, gate.event_fraction),
                          names=_scene_names(spec, gate.scene_key, sizes[gate.scene_key]))


def _event_size(dynamics: Any, scene: slice, fraction: float) -> np.ndarray:
    """(K,) the event size of each scene variable: `fraction` of its range in the dynamics' training play."""
    first = getattr(dynamics, "members", [dynamics])[0]  # an ensemble's members share the training range
    return (fraction * (first.high - first.low)[scene]).cpu().numpy()


def _scene_names(spec: Any, key: str, dim: int) -> list[str]:
    """The name of each dim of obs `key`: the env's tracked object there (EnvSpec.tracked_objects), else key_i
    (the names go into MLflow metric names, which allow no brackets)."""
    named = {where.start: name for name, (k, where) in spec.tracked_objects.items()
             if k == key and where.stop - where.start == 1}
    return [named.get(i, f"{key}_{i}") for i in range(dim)]


if __name__ == "__main__":
    run_main(main)
