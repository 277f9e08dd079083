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

from bench.probes.common import base_episodes, open_probe
from bench.probes.contact import replay_outcome
from diwa import paths
from diwa.envs.layout import SCENE_INDEX
from diwa.envs.skills import DRAWER_DELTA, SLIDER_DELTA
from diwa.world_model.dynamics import load_dynamics, stack_state, state_slices
from stages.common import repo_root

MOVES = {"open_drawer": ("drawer", DRAWER_DELTA), "close_drawer": ("drawer", DRAWER_DELTA),
         "move_slider_left": ("slider", SLIDER_DELTA), "move_slider_right": ("slider", SLIDER_DELTA)}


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
    probe = open_probe(args, args.episodes)
    params, featurizer = probe.params, probe.featurizer
    dynamics, keys = load_dynamics(args.dynamics or str(probe.root / paths.DYNAMICS), "cpu", made_by="train_dynamics")
    scene = state_slices({k: featurizer.model.obs_shapes[k][0] for k in keys}, keys)["scene"]
    for skill in args.skills:
        variable, delta = MOVES[skill]
        spec, policy, result = base_episodes(probe, skill)
        progress, claims = [], []
        for obs, actions, ok in zip(result.observations, result.actions, result.successes):
            if ok:
                continue
            real = torch.from_numpy(stack_state(obs, keys))  # (L+1, S)
            moved = real[:, scene][:, SCENE_INDEX[variable]] - real[0, scene][SCENE_INDEX[variable]]
            progress.append(float(moved.abs().max()) / delta)
            claims.append(replay_outcome(dynamics, real, actions, policy.cfg.execute, spec.skills[skill].success,
                                         scene)[0])
        progress_a, claims_a = np.array(progress), np.array(claims, bool)
        near = progress_a >= 0.5
        rate = (lambda m: f"{claims_a[m].mean():.2f}" if m.any() else "-")
        print(f"{skill:18s} real failures {len(progress_a):3d}: near {near.sum():3d} (replay claims {rate(near)}), "
              f"gross {(~near).sum():3d} (replay claims {rate(~near)}); near ones reached "
              f"{np.round(np.sort(progress_a[near]), 2).tolist()} of the move", flush=True)


if __name__ == "__main__":
    main()
