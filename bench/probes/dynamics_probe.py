"""Probe: is it the play data or the world model? A plain dynamics MLP on the true state, beside the RSSM.

    python -m bench.probes.dynamics_probe [--skills S ...] [--episodes 10] [--start-seed 5000] [--steps 4000]
                                          [--noise 0.3] [--dynamics PATH] [--threads 2]

Fine-tuning needs imagination to tell a chunk that works from one that nearly works. The RSSM does
not (imagination_fidelity's branching). This probe asks whether *any* model trained on the same play
could: an MLP is fitted on the play data's true low-dimensional state (proprio, scene) to predict the
state one chunk (policy.execute actions) later, a residual, with the same episode split as the world
model. It is then compared with the RSSM on two things:

The MLP is diwa.world_model.dynamics.ChunkDynamics (what `imagination.dynamics: state` imagines with).

1. held-out play windows: the scene's error one chunk ahead and eight chunks ahead (chained), in the
   world model's own units (mean squared error over dims, in units of each dim's play std);
2. the base policy's own real decisions (validation starts, never the evaluation ones): each chunk and
   a noisy copy (N(0, noise^2)) are executed from the same simulator state; how well each model
   predicts the chunk's real end, how well the two branches' predicted scene divergence correlates
   with the real one, and whether a real flip of the skill's oracle (at the chunk's end) is predicted.

The MLP reads the true state (the RSSM filters it from observations, which here are that same state),
so this bounds what the play data teaches about one-chunk contact outcomes. Not a test.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from bench.probes.common import validation_seeds
from diwa import paths
from diwa.config import load_stage_params
from diwa.data.hdf5 import EpisodeReader
from diwa.data.sequences import split_episodes
from diwa.policy import load_policy
from diwa.world_model.dynamics import ChunkDynamics, load_dynamics, stack_state, train_chunk_dynamics
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import make_env, repo_root, skill_spec


KEYS = ("proprio", "scene")


def _state(obs: dict) -> np.ndarray:
    """concat(proprio, scene) of one frame (S,) or of frames (T, S)."""
    return stack_state(obs, KEYS)


def _scene_error(world_model, predicted: np.ndarray, real: np.ndarray, scene: slice) -> np.ndarray:
    """Per-sample scene MSE in units of the world model's per-dim play std (its open_loop_errors units)."""
    std = world_model.normalizers["scene"].std.cpu().numpy()
    return (((predicted[..., scene] - real[..., scene]) / std) ** 2).mean(-1)


@torch.no_grad()
def play_errors(dynamics: ChunkDynamics, world_model, val_eps: list, chunk: int, chunks: int, context: int,
                windows: int, rng: np.random.Generator) -> dict[str, list[float]]:
    """Scene error at 1 and `chunks` chunks ahead on held-out play windows: MLP (chained), RSSM modes, copy-last."""
    featurizer = Featurizer(world_model)
    horizon = chunk * chunks
    valid = [e for e in val_eps if e.length >= context + horizon]
    picks = [(valid[i], int(rng.integers(0, valid[i].length - context - horizon + 1)))
             for i in rng.integers(0, len(valid), windows)]
    proprio_dim = val_eps[0].obs["proprio"].shape[-1]
    scene = slice(proprio_dim, None)
    out: dict[str, list[float]] = {"mlp": [], "rssm": [], "copy_last": []}
    states = np.stack([_state(ep.obs)[s: s + context + horizon] for ep, s in picks])  # (N, C+H, S)
    acts = np.stack([ep.actions[s: s + context + horizon] for ep, s in picks]).astype(np.float32)  # (N, C+H, A)
    # RSSM: filter the context (filter_batch takes the actions after each frame), imagine with the recorded actions
    obs = {k: np.stack([ep.obs[k][s: s + context] for ep, s in picks]).astype(np.float32) for k in KEYS}
    feats = featurizer.filter_batch(obs, acts[:, :context])[:, -1]  # (N, D)
    imagined = featurizer.decode(featurizer.imagine(feats, acts[:, context - 1: context - 1 + horizon]))
    rssm = np.concatenate([imagined[k] for k in KEYS], -1)  # (N, H, S)
    mlp = dynamics.rollout(torch.as_tensor(states[:, context - 1]),
                           torch.as_tensor(acts[:, context - 1: context - 1 + horizon])).numpy()  # (N, H, S)
    for c in (1, chunks):
        real = states[:, context - 1 + c * chunk]
        out["mlp"].append(float(_scene_error(world_model, mlp[:, c * chunk - 1], real, scene).mean()))
        out["rssm"].append(float(_scene_error(world_model, rssm[:, c * chunk - 1], real, scene).mean()))
        out["copy_last"].append(float(_scene_error(world_model, states[:, context - 1], real, scene).mean()))
    return out


def _real_chunk(env, actions: np.ndarray) -> tuple[dict, list[dict]]:
    """Execute a chunk for real: the last observation and every (obs, action) on the way."""
    frames = []
    for action in actions:
        obs, _, _, _, info = env.step(action)
        frames.append({"obs": obs, "action": action, "success": bool(info.get("success", False))})
    return frames[-1]["obs"], frames


def _correlation(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.corrcoef(x, y)[0, 1]) if len(x) > 1 and x.std() > 0 and y.std() > 0 else float("nan")


@torch.no_grad()
def policy_decisions(env, policy, featurizer: Featurizer, dynamics: ChunkDynamics, oracle, skill: str,
                     start_seeds: list[int], noise: float, max_steps: int, seed: int) -> dict[str, float]:
    """Branch the base policy's real decisions (chunk vs noisy chunk); how MLP and RSSM predict each chunk's end."""
    sim = getattr(env, "unwrapped", env)
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    low, high = env.action_space.low, env.action_space.high
    execute, horizon = policy.cfg.execute, policy.cfg.obs_horizon
    proprio_dim = featurizer.model.obs_shapes["proprio"][0]
    scene = slice(proprio_dim, None)
    rows: dict[str, list] = {k: [] for k in ("real", "mlp", "rssm", "copy", "start")}  # per decision: (2, S) / (S,)
    for start_seed in start_seeds:
        obs, _ = env.reset(seed=int(start_seed), options={"skill": skill})
        state, feats = featurizer.step(featurizer.initial(1), {k: np.asarray(obs[k])[None] for k in KEYS},
                                       np.zeros((1, env.action_space.shape[0]), np.float32), np.ones(1, bool))
        history, start_state, done, steps = [feats[0]] * horizon, _state(obs), False, 0
        while steps < max_steps and not done:
            cond = torch.as_tensor(np.stack(history[-horizon:]))[None]  # (1, To, D)
            chunk = policy.act_batch(cond)[0, :execute].numpy().astype(np.float32)  # (Ta, A)
            noisy = np.clip(chunk + noise * rng.standard_normal(chunk.shape), low, high).astype(np.float32)
            saved, ends = sim.get_state(), []
            for branch in (noisy, chunk):  # the policy's own chunk last: the episode goes on from it
                sim.set_state(saved)
                last, frames = _real_chunk(env, branch)
                ends.append(_state(last))
            both = np.stack([chunk, noisy])  # (2, Ta, A)
            now = _state(obs)
            rows["real"].append(np.stack([ends[1], ends[0]]))
            rows["mlp"].append(dynamics(torch.as_tensor(np.stack([now, now])), torch.as_tensor(both))[:, -1].numpy())
            dream = featurizer.decode(featurizer.imagine(np.repeat(history[-1][None], 2, 0), both)[:, -1])
            rows["rssm"].append(np.concatenate([dream[k] for k in KEYS], -1))
            rows["copy"].append(np.stack([now, now]))
            rows["start"].append(start_state)
            for frame in frames:  # the policy's chunk, for real: filter it and go on
                steps += 1
                state, feats = featurizer.step(state, {k: np.asarray(frame["obs"][k])[None] for k in KEYS},
                                               frame["action"][None], np.zeros(1, bool))
                history.append(feats[0])
                done |= frame["success"]
            obs = frames[-1]["obs"]
    real, start = np.stack(rows["real"]), np.stack(rows["start"])  # (P, 2, S), (P, S)
    scene_dims = list(range(proprio_dim, real.shape[-1]))

    def wins(states: np.ndarray) -> np.ndarray:  # (P, 2) the oracle at each branch's chunk end
        return np.array([[oracle(s[scene_dims], b[scene_dims]) for b in pair] for s, pair in zip(start, states)])

    real_wins = wins(real)
    real_flip = real_wins[:, 0] != real_wins[:, 1]
    real_gap = np.linalg.norm(real[:, 0, scene] - real[:, 1, scene], axis=-1)
    out: dict[str, float] = {"decisions": float(len(real)), "real_flips": float(real_flip.sum())}
    for name in ("mlp", "rssm", "copy"):
        pred = np.stack(rows[name])
        out[f"{name}_error"] = float(_scene_error(featurizer.model, pred[:, 0], real[:, 0], scene).mean())
        if name == "copy":
            continue
        out[f"{name}_corr"] = _correlation(real_gap, np.linalg.norm(pred[:, 0, scene] - pred[:, 1, scene], axis=-1))
        pred_wins = wins(pred)
        flips = pred_wins[:, 0] != pred_wins[:, 1]
        out[f"{name}_flip_given_flip"] = float(flips[real_flip].mean()) if real_flip.any() else float("nan")
        out[f"{name}_flip_given_none"] = float(flips[~real_flip].mean())
        out[f"{name}_win_agree"] = float((pred_wins == real_wins).mean())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default=str(repo_root() / "params.yaml"))
    parser.add_argument("--skills", nargs="*", default=None)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--start-seed", type=int, default=5000)
    parser.add_argument("--noise", type=float, default=0.3)
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--dynamics", default=None,
                        help=f"a train_dynamics checkpoint (e.g. {paths.DYNAMICS}) instead of training one here")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    root = repo_root()
    params = load_stage_params(args.params, ["env", "demos", "world_model", "policy", "evaluate"])
    seeds = validation_seeds(params.evaluate, args.start_seed, args.episodes)
    world_model = load_world_model(str(root / paths.WORLD_MODEL))[0].eval()
    with EpisodeReader(root / paths.PLAY, kind="play", required_obs=list(KEYS)) as reader:
        episodes = list(reader)
    train_ids, val_ids = split_episodes(len(episodes), params.world_model.val_fraction,
                                        np.random.default_rng(params.seed))  # the world model's split
    chunk = params.policy.execute
    if args.dynamics:
        dynamics, keys = load_dynamics(args.dynamics)
        if keys != list(KEYS) or dynamics.chunk != chunk:
            raise SystemExit(f"{args.dynamics} models {keys} over chunks of {dynamics.chunk}, "
                             f"not {list(KEYS)} / {chunk}")
        print(f"dynamics MLP from {args.dynamics}")
    else:
        began = time.monotonic()
        train = [episodes[i] for i in train_ids]
        dynamics = train_chunk_dynamics([_state(e.obs) for e in train], [e.actions for e in train], chunk,
                                        steps=args.steps, batch=args.batch, seed=params.seed)
        print(f"dynamics MLP trained in {time.monotonic() - began:.0f} s on {len(train_ids)} play episodes")
    torch.set_grad_enabled(False)
    play = play_errors(dynamics, world_model, [episodes[i] for i in val_ids], chunk, 8,
                       params.world_model.eval_context, 256, np.random.default_rng(params.seed + 2))
    print(f"held-out play, scene MSE (play-std units) 1 chunk ({chunk} steps) / 8 chunks ahead:")
    for name, errs in play.items():
        print(f"  {name:9s} {errs[0]:.4f} / {errs[1]:.4f}")
    featurizer = Featurizer(world_model)
    env_cfg = params.env.model_copy(update={"obs_keys": list(KEYS)})
    table = []
    for skill in args.skills or params.demos.skills:
        spec = skill_spec(params.env.name, skill)
        env = make_env(spec, env_cfg, skill=skill)
        policy = load_policy(str(root / paths.policy(skill, params.seeds[0], "base")))
        row = policy_decisions(env, policy, featurizer, dynamics, spec.skills[skill].success, skill,
                               seeds, args.noise, params.evaluate.max_steps, params.seed)
        table.append(row)
        print(f"{skill:20s} {int(row['decisions'])} decisions, {int(row['real_flips'])} real flips | scene error "
              f"mlp {row['mlp_error']:.4f} rssm {row['rssm_error']:.4f} copy {row['copy_error']:.4f} | divergence "
              f"corr mlp {row['mlp_corr']:+.2f} rssm {row['rssm_corr']:+.2f} | flip seen given real flip mlp "
              f"{row['mlp_flip_given_flip']:.2f} rssm {row['rssm_flip_given_flip']:.2f} (given none "
              f"{row['mlp_flip_given_none']:.2f} / {row['rssm_flip_given_none']:.2f})", flush=True)
    print("mean over skills:")
    for key in table[0]:
        print(f"  {key:22s} {np.nanmean([r[key] for r in table]):.4f}")


if __name__ == "__main__":
    main()
