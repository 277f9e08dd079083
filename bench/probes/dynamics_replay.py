"""Probe: where does the state dynamics MLP go wrong? Real base episodes replayed through it open loop.

    python -m bench.probes.dynamics_replay [--skills S ...] [--episodes 20] [--start-seed 5000]
                                           [--params params.yaml] [--dynamics PATH] [--trace SEED]

imagination_fidelity's `replay` columns say how often a real failure, its actions replayed in imagination,
is imagined a success. This says why, per episode: each base-policy episode (validation starts, never
the evaluation ones) is run for real; its executed actions are then fed, chunk by chunk, to the dynamics
model from the real start state, as fine-tuning's imagination does (no correction by real states). It
prints, per episode, the real outcome, the end-effector error after 16 steps and at the end (cm), and
how far the scene moved (its largest dim change) for real and in the MLP's rollout. `--trace SEED` also prints that
episode's real and imagined trajectories every chunk. Last, per skill, one chunk at a time from the real states
(no compounding): the palm's error after a chunk, and how often the skill's joint moved by over 4 mm in a chunk
for real, in the prediction, or both. Not a test.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from bench.probes.common import validation_seeds
from diwa import paths
from diwa.config import load_stage_params
from diwa.envs.play import OBJECT_JOINT
from diwa.envs.playtable import SCENE_INDEX
from diwa.envs.skills import SKILLS
from diwa.evaluation import evaluate_policy
from diwa.policy import load_policy
from diwa.world_model.dynamics import load_dynamics, stack_state, state_slices
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import make_env, repo_root, skill_spec


@torch.no_grad()
def replay(dynamics, start: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The dynamics' open-loop states (L+1, S) from a real start state (S,) under the executed actions (L, A).

    A last partial chunk is padded with zero actions, as imagination's replay does; its padded
    frames are dropped.
    """
    acts = torch.from_numpy(actions).float()
    acts = torch.cat([acts, acts.new_zeros(-len(acts) % dynamics.chunk, acts.shape[1])])  # (L', A) whole chunks
    frames = dynamics.rollout(torch.from_numpy(start[None]).float(), acts[None])[0].numpy()  # (L', S)
    return np.concatenate([start[None], frames[: len(actions)]])


@torch.no_grad()
def one_chunk_contacts(dynamics, starts: np.ndarray, actions: np.ndarray, frames: np.ndarray, joint: int,
                       moved: float = 0.004) -> str:
    """Chunks predicted from real states (N, S) under real actions (N, Ta, A) against real frames (N, Ta, S)."""
    predicted = dynamics(torch.from_numpy(starts).float(), torch.from_numpy(actions).float()).numpy()  # (N, Ta, S)
    palm_error = np.linalg.norm(predicted[:, -1, :3] - frames[:, -1, :3], axis=1).mean() * 100
    real, imagined = (np.abs(f[:, -1, joint] - starts[:, joint]) > moved for f in (frames, predicted))
    return (f"one chunk from real states ({len(starts)} chunks): palm error {palm_error:.2f} cm; joint moved > "
            f"{moved * 1000:.0f} mm: both {int((real & imagined).sum())}, real only {int((real & ~imagined).sum())}, "
            f"imagined only {int((~real & imagined).sum())}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default=str(repo_root() / "params.yaml"))
    parser.add_argument("--skills", nargs="*", default=None)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--start-seed", type=int, default=5000)
    parser.add_argument("--dynamics", default=None, help=f"a train_dynamics checkpoint (default: {paths.DYNAMICS})")
    parser.add_argument("--trace", type=int, default=None, help="print this start seed's trajectories")
    args = parser.parse_args()
    root = repo_root()
    params = load_stage_params(args.params, ["env", "demos", "evaluate"], [])
    world_model, _ = load_world_model(str(root / paths.WORLD_MODEL), "cpu")
    featurizer = Featurizer(world_model, "cpu")
    dynamics, keys = load_dynamics(args.dynamics or str(root / paths.DYNAMICS))
    scene = state_slices({k: world_model.obs_shapes[k][0] for k in keys}, keys)["scene"]  # its dims in the state
    env_cfg = params.env.model_copy(update={"obs_keys": list(world_model.obs_shapes)})
    seeds = validation_seeds(params.evaluate, args.start_seed, args.episodes)
    for skill in args.skills or params.demos.skills:
        spec = skill_spec(params.env.name, skill)
        envs = [make_env(spec, env_cfg, skill=skill) for _ in range(min(10, len(seeds)))]
        policy = load_policy(str(root / paths.policy(skill, params.seeds[0], "base")), "cpu")
        torch.manual_seed(0)
        result = evaluate_policy(envs, policy.act, featurizer, skill=skill, start_seeds=seeds,
                                 max_steps=params.evaluate.max_steps, execute=policy.cfg.execute)
        print(f"== {skill}: real success {np.mean(result.successes):.2f} over {len(seeds)} episodes")
        print("  seed  real  steps  ee error @16 / end (cm)  scene moved: real / imagined")
        chunk_starts, chunk_actions, chunk_frames = [], [], []
        for seed, success, actions in zip(seeds, result.successes, result.actions):
            obs, _ = envs[0].reset(seed=seed, options={"skill": skill})
            real = [stack_state(obs, keys)]
            for action in actions:  # the same actions again: the env is deterministic given its seed
                obs, *_ = envs[0].step(action)
                real.append(stack_state(obs, keys))
            real_states = np.stack(real)  # (L+1, S)
            for t in range(0, len(actions) - dynamics.chunk + 1, dynamics.chunk):
                chunk_starts.append(real_states[t])
                chunk_actions.append(actions[t: t + dynamics.chunk])
                chunk_frames.append(real_states[t + 1: t + 1 + dynamics.chunk])
            imagined = replay(dynamics, real_states[0], actions)  # (L+1, S)
            n = len(imagined)
            ee_error = np.linalg.norm(imagined[:, :3] - real_states[:n, :3], axis=1) * 100
            moved = [float(np.abs(s[n - 1, scene] - s[0, scene]).max()) for s in (real_states, imagined)]
            print(f"  {seed}  {str(bool(success)):5s}  {len(actions):4d}  {ee_error[min(16, n - 1)]:7.2f} / "
                  f"{ee_error[-1]:6.2f}  {moved[0]:.3f} / {moved[1]:.3f}")
            if args.trace == seed:
                print("    t   real ee xyz (cm)        imagined ee xyz (cm)    real scene          imagined scene")
                for t in range(0, n, policy.cfg.execute):
                    print(f"    {t:3d} {np.round(real_states[t, :3] * 100, 1)} {np.round(imagined[t, :3] * 100, 1)} "
                          f"{np.round(real_states[t, scene], 3)} {np.round(imagined[t, scene], 3)}")
        joint = scene.start + SCENE_INDEX[OBJECT_JOINT[next(iter(SKILLS[skill].precondition))]]
        print("  " + one_chunk_contacts(dynamics, np.stack(chunk_starts), np.stack(chunk_actions),
                                        np.stack(chunk_frames), joint))


if __name__ == "__main__":
    main()
