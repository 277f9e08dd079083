"""Probe: are the real failures that imagination calls successes near-completions or misses?

    python -m bench.probes.completion [--skills move_slider_left ...] [--dynamics PATH] [--start-seed 5000]
                                      [--episodes 100]

For the skills whose oracle is a move of one scene variable by a threshold (drawers, sliders), the base policy
runs `--episodes` real episodes from the validation starts; each real failure's actions are replayed open loop in
the state dynamics (as `bench.probes.contact` does, the skill's oracle on the imagined state, no support check).
Per skill: how many real failures came within half the move or closer (*near*: the real variable's largest move
>= 0.5 of the threshold) and how many did not (*gross*), and on each group how often the replay claims the
success. A near-completion that ends at 0.9 of the move needs the replay right to ~1 cm after a 10 cm push.
Not a test; it reads data/world_model.pt, data/dynamics.pt and the base policies.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from bench.probes.common import validation_seeds
from diwa import paths
from diwa.config import load_stage_params
from diwa.envs.layout import SCENE_INDEX
from diwa.envs.skills import DRAWER_DELTA, SLIDER_DELTA
from diwa.evaluation.rollout import evaluate_policy, numpy_act
from diwa.policy import load_policy
from diwa.world_model.dynamics import load_dynamics, stack_state, state_slices
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import make_env, repo_root, skill_spec

MOVES = {"open_drawer": ("drawer", DRAWER_DELTA), "close_drawer": ("drawer", DRAWER_DELTA),
         "move_slider_left": ("slider", SLIDER_DELTA), "move_slider_right": ("slider", SLIDER_DELTA)}


def replay_claims(dynamics, real: torch.Tensor, actions: np.ndarray, execute: int, success, scene: slice) -> bool:
    """Whether the skill's oracle finds the success at some chunk's end when the real episode's actions (L, A) are
    replayed open loop from its first state (real (L+1, S))."""
    padded = torch.from_numpy(np.concatenate([actions, np.zeros(((-len(actions)) % execute, actions.shape[1]),
                                                                 np.float32)]))
    start, state = real[0, scene].double().numpy(), real[0].clone()
    for lo in range(0, len(padded), execute):
        with torch.no_grad():
            state = dynamics(state[None], padded[None, lo: lo + execute])[0, -1]
        if success(start, state[scene].double().numpy()):
            return True
    return False


def main() -> None:
    """Print one row per skill: near and gross real failures, and the replay's claims on each."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default=str(repo_root() / "params.yaml"))
    parser.add_argument("--skills", nargs="*", default=list(MOVES), choices=list(MOVES))
    parser.add_argument("--dynamics", default=None, help="default: data/dynamics.pt (e.g. a gate_screen candidate's)")
    parser.add_argument("--start-seed", type=int, default=5000)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    root = repo_root()
    params = load_stage_params(args.params, ["env", "evaluate"])
    starts = validation_seeds(params.evaluate, args.start_seed, args.episodes)
    model, _ = load_world_model(str(root / paths.WORLD_MODEL), "cpu", made_by="train_world_model")
    featurizer = Featurizer(model, "cpu")
    dynamics, keys = load_dynamics(args.dynamics or str(root / paths.DYNAMICS), "cpu", made_by="train_dynamics")
    scene = state_slices({k: model.obs_shapes[k][0] for k in keys}, keys)["scene"]
    for skill in args.skills:
        variable, delta = MOVES[skill]
        spec = skill_spec(params.env.name, skill)
        env_cfg = params.env.model_copy(update={"obs_keys": list(model.obs_shapes)})
        envs = [make_env(spec, env_cfg, skill=skill) for _ in range(params.evaluate.num_envs)]
        policy = load_policy(str(root / paths.policy(skill, params.seeds[0], "base")), "cpu", made_by="pretrain_policy")
        torch.manual_seed(params.seeds[0])
        result = evaluate_policy(envs, numpy_act(policy.act_batch, "cpu"), featurizer, skill=skill,
                                 start_seeds=starts, max_steps=params.evaluate.max_steps, execute=policy.cfg.execute)
        progress, claims = [], []
        for obs, actions, ok in zip(result.observations, result.actions, result.successes):
            if ok:
                continue
            real = torch.from_numpy(stack_state(obs, keys))  # (L+1, S)
            moved = real[:, scene][:, SCENE_INDEX[variable]] - real[0, scene][SCENE_INDEX[variable]]
            progress.append(float(moved.abs().max()) / delta)
            claims.append(replay_claims(dynamics, real, actions, policy.cfg.execute, spec.skills[skill].success, scene))
        progress_a, claims_a = np.array(progress), np.array(claims, bool)
        near = progress_a >= 0.5
        rate = (lambda m: f"{claims_a[m].mean():.2f}" if m.any() else "-")
        print(f"{skill:18s} real failures {len(progress_a):3d}: near {near.sum():3d} (replay claims {rate(near)}), "
              f"gross {(~near).sum():3d} (replay claims {rate(~near)}); near ones reached "
              f"{np.round(np.sort(progress_a[near]), 2).tolist()} of the move", flush=True)


if __name__ == "__main__":
    main()
