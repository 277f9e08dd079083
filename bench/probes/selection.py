"""Probe: optimisation pressure in imagination, executed for real. Does picking chunks by the imagined reward help?

    python -m bench.probes.selection [--skills S ...] [--episodes 30] [--start-seed 5000] [--candidates 1 2 8 32]
                                     [--rewards classifier decoded_oracle] [--second-world-model PATH]

At every decision of a real episode the base policy samples M chunks; each is imagined one chunk
ahead from the world model's filtered features and the one the reward rates highest is executed
(M = 1 is the base policy). `classifier` is fine-tuning's reward (params imagination), `decoded_oracle`
the skill's success rule on the decoded imagined scene (privileged: the best a reward read from
imagination can do). A reward fine-tuning can trust gives more real success as M grows; one that
imagination lets the policy exploit gives less. With --second-world-model (trained on the same play
with another seed; it filters the same real frames), `agreement` executes the chunk on which the
two models' decoded scenes agree most, the premise of ensemble-disagreement penalties (MOPO, MOReL).
Start seeds default to the validation range, never the evaluation starts. Not a test.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from bench.probes.common import validation_seeds
from diwa import paths
from diwa.config import load_stage_params
from diwa.imagination import build_reward
from diwa.policy import load_policy
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import make_env, repo_root, skill_spec


def _filter(featurizers: list[Featurizer], states: list, obs: dict, action: np.ndarray,
            first: bool) -> tuple[list, list]:
    """One real frame through every world model: new states and features (1, D) each."""
    keys = list(featurizers[0].model.obs_shapes)
    out = [fz.step(s, {k: np.asarray(obs[k])[None] for k in keys}, action[None], np.array([first]))
           for fz, s in zip(featurizers, states)]
    return [o[0] for o in out], [o[1] for o in out]


def run_episode(env, policy, featurizers: list[Featurizer], rewards: dict, mode: str, candidates: int, seed: int,
                skill: str, max_steps: int) -> bool:
    """One real episode in which every decision executes the best of `candidates` chunks under `mode`."""
    obs, _ = env.reset(seed=seed, options={"skill": skill})
    states, feats = _filter(featurizers, [fz.initial(1) for fz in featurizers], obs,
                            np.zeros(env.action_space.shape, np.float32), True)
    start = torch.as_tensor(feats[0]).repeat(candidates, 1)  # (M, D) the episode's start, for start-relative rules
    steps, execute = 0, policy.cfg.execute
    while steps < max_steps:
        cond = torch.as_tensor(np.repeat(feats[0][:, None], candidates, 0))  # (M, 1, D)
        chunks = policy.act_batch(cond).cpu().numpy()[:, :execute]  # (M, Ta, A)
        pick = 0
        if candidates > 1:
            imagined = [fz.imagine(np.repeat(f, candidates, 0), chunks)  # (M, Ta, D) per world model
                        for fz, f in zip(featurizers, feats)]
            if mode == "agreement":
                scenes = [fz.decode(im)["scene"] for fz, im in zip(featurizers, imagined)]  # (M, Ta, S)
                pick = int(np.argmin(np.linalg.norm(scenes[0] - scenes[1], axis=-1).sum(-1)))
            else:
                score = rewards[mode](torch.as_tensor(imagined[0][:, -1]), start).cpu().numpy()  # (M,)
                best = np.flatnonzero(score == score.max())
                pick = int(best[0])  # ties (all zero, mostly): the first sample, as the base policy would
        for action in chunks[pick]:
            obs, _, _, _, info = env.step(action)
            steps += 1
            if info.get("success", False):
                return True
            states, feats = _filter(featurizers, states, obs, action.astype(np.float32), False)
            if steps >= max_steps:
                break
    return False


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default=str(repo_root() / "params.yaml"))
    parser.add_argument("--skills", nargs="*", default=None)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--start-seed", type=int, default=5000)
    parser.add_argument("--candidates", type=int, nargs="+", default=[1, 2, 8, 32])
    parser.add_argument("--rewards", nargs="+", default=["classifier", "decoded_oracle"],
                        choices=["classifier", "decoded_oracle"])
    parser.add_argument("--second-world-model", default=None)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_grad_enabled(False)
    root = repo_root()
    params = load_stage_params(args.params, ["env", "demos", "evaluate"])
    seeds = validation_seeds(params.evaluate, args.start_seed, args.episodes)
    featurizers = [Featurizer(load_world_model(str(root / paths.WORLD_MODEL))[0])]
    modes = list(args.rewards)
    if args.second_world_model:
        featurizers.append(Featurizer(load_world_model(args.second_world_model)[0]))
        modes.append("agreement")
    env_cfg = params.env.model_copy(update={"obs_keys": list(featurizers[0].model.obs_shapes)})
    table: dict[tuple[str, int], list[float]] = {}
    for skill in args.skills or params.demos.skills:
        spec = skill_spec(params.env.name, skill)
        env = make_env(spec, env_cfg, skill=skill)
        policy = load_policy(str(root / paths.policy(skill, params.seeds[0], "base")))
        rewards = {name: build_reward(name, featurizers[0].model, spec.skills[skill].success,
                                      str(root / paths.classifier(skill)), "cpu") for name in args.rewards}
        cells = []
        for mode in modes:
            for m in args.candidates:
                if m == 1 and mode != modes[0]:
                    continue  # M = 1 is the base policy whatever the mode
                torch.manual_seed(0)
                wins = [run_episode(env, policy, featurizers, rewards, mode, m, start, skill,
                                    params.evaluate.max_steps) for start in seeds]
                key = ("base", 1) if m == 1 else (mode, m)
                table.setdefault(key, []).append(float(np.mean(wins)))
                cells.append(f"{key[0]} M={m}: {np.mean(wins):.2f}")
        print(f"{skill:20s} " + " | ".join(cells), flush=True)
    print("mean over skills (real success, " + f"{args.episodes} episodes each from seed {args.start_seed}):")
    base = np.mean(table.get(("base", 1), [np.nan]))
    for (mode, m), rates in table.items():
        print(f"  {mode:15s} M={m:3d}: {np.mean(rates):.3f}  ({100 * (np.mean(rates) - base):+.1f} pts vs base)")


if __name__ == "__main__":
    main()
