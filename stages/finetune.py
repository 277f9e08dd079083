"""Stage finetune: PPO over the denoising chain inside the world model → data/policy/<skill>/seed<N>/finetuned.pt.

No simulator is built or stepped: start states are features of real frames from the datasets
(every demo's first frame, and play frames where the skill's precondition holds), chunks run in the
world model's prior, and the reward is the latent success classifier at each chunk's end
(`finetune.reward: decoded_oracle` swaps in the skill's oracle on the decoded scene, an ablation).
With `finetune.dynamics: state` the chunks run in the state dynamics MLP (data/dynamics.pt) instead,
its predicted frames filtered by the RSSM's posterior.
"""
from __future__ import annotations

import time
from typing import Sequence

import numpy as np
import torch

from diwa.config import load_stage_params, params_hash, resolve_device
from diwa.data.hdf5 import EpisodeReader
from diwa.data.labels import precondition_mask
from diwa.errors import ConfigError, DataError
from diwa.policy import load_policy, policy_checkpoint
from diwa.rl.dream import DreamEnv
from diwa.rl.finetune import finetune
from diwa.rl.ppo import DiffusionPPO
from diwa.rl.state_dream import StateDreamEnv
from diwa.tracking import stage_run
from diwa.dynamics import stack_state
from diwa.world_model.train import load_world_model
from stages.common import (WORLD_MODEL, parse_args, progress, repo_root, reward_function, run_key, run_main,
                           save_figure, save_torch, seeded_params, skill_argument, skill_spec, state_dream_kwargs,
                           write_json)

PLAY_LATENTS = "data/latents/play.hdf5"
PLAY = "data/play.hdf5"
LOGGED = ("imagined_success_rate", "imagined_return", "success_prob_mean", "approx_kl", "clip_fraction",
          "value_loss", "policy_loss", "bc_loss", "std", "ratio", "epochs", "seconds", "episodes")



def start_features(skill_name: str, spec, root, max_play: int, rng: np.random.Generator,
                   state_keys: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray | None, dict]:
    """Imagination start states (N, D): every demo's first frame plus play frames meeting the precondition.

    With `state_keys`, also those frames' vector states (N, S) (stack_state of the recorded obs), for
    the state dynamics model; None otherwise.
    """
    with EpisodeReader(root / f"data/latents/{skill_name}.hdf5", kind="latents") as reader:
        demo_starts = reader.array("start_features")  # (N, D)
    index = {name: sl.start for name, (key, sl) in spec.tracked_objects.items() if key == "scene"}
    play_starts, play_states = [], []
    if max_play > 0:
        recorded = _play_states(root, state_keys) if state_keys else {}
        with EpisodeReader(root / PLAY_LATENTS, kind="latents", required_obs=["features", "scene"]) as reader:
            for episode in reader:
                mask = precondition_mask(spec.skills[skill_name], episode.obs["scene"], index)
                if mask is not None:
                    play_starts.append(episode.obs["features"][mask])
                    if state_keys:
                        play_states.append(_match(recorded, episode.obs["scene"])[mask])
    play = np.concatenate(play_starts) if play_starts else np.zeros((0, demo_starts.shape[1]), np.float32)
    pick = np.arange(len(play))
    if len(play) > max_play:
        pick = rng.choice(len(play), max_play, replace=False)
        play = play[pick]
    counts = {"demo_starts": len(demo_starts), "play_starts": len(play)}
    if not state_keys:
        return np.concatenate([demo_starts, play]).astype(np.float32), None, counts
    with EpisodeReader(root / f"data/demos/{skill_name}.hdf5", kind="demos", required_obs=state_keys) as reader:
        demo_states = np.stack([stack_state({k: ep.obs[k][0] for k in state_keys}, state_keys) for ep in reader])
    if len(demo_states) != len(demo_starts):
        raise DataError(f"data/demos/{skill_name}.hdf5 has {len(demo_states)} demos but its latents "
                        f"{len(demo_starts)} start features: re-run encode_demos")
    play_rows = np.concatenate(play_states)[pick] if play_states else np.zeros((0, demo_states.shape[1]), np.float32)
    states = np.concatenate([demo_states, play_rows])
    return np.concatenate([demo_starts, play]).astype(np.float32), states.astype(np.float32), counts


def _play_states(root, keys: Sequence[str]) -> dict[bytes, np.ndarray]:
    """Play episodes' vector states (T, S), keyed by their scene array's bytes (encode_play may reorder episodes)."""
    with EpisodeReader(root / PLAY, kind="play", required_obs=list(keys) + ["scene"]) as reader:
        return {np.ascontiguousarray(ep.obs["scene"]).tobytes(): stack_state(ep.obs, keys) for ep in reader}


def _match(recorded: dict[bytes, np.ndarray], scene: np.ndarray) -> np.ndarray:
    states = recorded.get(np.ascontiguousarray(scene).tobytes())
    if states is None:
        raise DataError(f"{PLAY_LATENTS} has an episode that {PLAY} does not: re-run encode_play")
    return states


def _imagined_envs(cfg, skill: str, spec, root, world_model, reward_fn, policy, rng: np.random.Generator, device,
                   seed: int) -> tuple[DreamEnv | StateDreamEnv, dict]:
    """The imagined envs finetune.dynamics asks for, and how many demo and play starts they draw from."""
    generator = torch.Generator().manual_seed(seed)
    if cfg.dynamics == "rssm":
        starts, _, counts = start_features(skill, spec, root, cfg.play_starts, rng)
        return DreamEnv(world_model, reward_fn, torch.from_numpy(starts).to(device), num_envs=cfg.envs,
                        max_episode_steps=cfg.max_episode_steps, obs_horizon=policy.cfg.obs_horizon,
                        success_threshold=cfg.success_threshold, sample_latents=cfg.sample_latents,
                        success_frames=cfg.success_frames, generator=generator), counts
    if policy.cfg.obs_horizon != 1 or cfg.success_frames != 1 or cfg.sample_latents:
        raise ConfigError("finetune.dynamics: state supports policy.obs_horizon 1, finetune.success_frames 1 and "
                          "finetune.sample_latents false")
    kwargs = state_dream_kwargs(cfg, skill, spec, world_model, reward_fn, policy.cfg.execute, device)
    starts, states, counts = start_features(skill, spec, root, cfg.play_starts, rng,
                                            state_keys=list(kwargs["obs_keys"]))
    return StateDreamEnv(start_feats=torch.from_numpy(starts).to(device),
                         start_states=torch.from_numpy(states).to(device), num_envs=cfg.envs,
                         max_episode_steps=cfg.max_episode_steps, generator=generator, **kwargs), counts


def _curve_plot(history: list[dict], skill: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    its = [h["iteration"] for h in history]
    ax.plot(its, [h["imagined_success_rate"] for h in history], "o-", label="imagined success rate")
    ax.plot(its, [h["success_prob_mean"] for h in history], "s--", label="mean classifier P(success)")
    ax.set_xlabel("PPO iteration")
    ax.set_ylim(0, 1)
    ax.set_title(f"fine-tuning in imagination: {skill}")
    ax.legend()
    fig.tight_layout()
    return fig


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv, skill_argument("skill to fine-tune", seeded=True))
    params = seeded_params(load_stage_params(args.params, ["env", "finetune", "tracking"], args.overrides), args.seed)
    cfg, root, skill = params.finetune, repo_root(), args.skill
    key = run_key(skill, params.seed)
    spec = skill_spec(params.env.name, skill)
    device = resolve_device(params.device)
    torch.manual_seed(params.seed)
    rng = np.random.default_rng(params.seed)
    world_model, _ = load_world_model(str(root / WORLD_MODEL), device)
    world_model.requires_grad_(False)
    reward_fn = reward_function(cfg, skill, spec, world_model, device)
    policy = load_policy(str(root / f"data/policy/{key}/base.pt"), device)
    env, start_counts = _imagined_envs(cfg, skill, spec, root, world_model, reward_fn, policy, rng, device,
                                       params.seed)
    ppo = DiffusionPPO(policy, cfg, device)
    section = {"seed": params.seed, "device": params.device, "finetune": cfg.model_dump(), **start_counts}
    with stage_run("finetune", repo_root=root, cfg=params.tracking, params=section, skill=skill,
                   seed=params.seed, params_hash=params_hash(params, ["finetune"])) as run, progress() as bar:
        task = bar.add_task(f"finetune {skill}", total=cfg.iterations)
        start = time.perf_counter()

        def on_iteration(iteration: int, row: dict[str, float]) -> None:
            bar.advance(task)
            run.log_metrics({k: row[k] for k in LOGGED if k in row and np.isfinite(row[k])}, step=iteration)
            run.log_metrics({"wall_seconds": time.perf_counter() - start}, step=iteration)

        history = finetune(ppo, env, cfg, execute=policy.cfg.execute, seed=params.seed, on_iteration=on_iteration)
        tuned = ppo.policy.eval()
        save_torch(policy_checkpoint(tuned, tuned.cfg, tuned.cond_dim, tuned.action_dim),
                   root / f"data/policy/{key}/finetuned.pt")
        first, last = history[0], history[-1]
        metrics = {"iterations": cfg.iterations, "env_steps": 0,
                   "imagined_success_rate": {"first": first["imagined_success_rate"],
                                             "last": last["imagined_success_rate"]},
                   "success_prob_mean": {"first": first["success_prob_mean"], "last": last["success_prob_mean"]},
                   "approx_kl_last": last["approx_kl"], "seconds": time.perf_counter() - start, **start_counts,
                   "history": [{k: v for k, v in h.items()} for h in history]}
        write_json(root / f"data/metrics/finetune/{key}.json", metrics)
        run.log_metrics({"env_steps": 0, "seconds": metrics["seconds"]})
        plot = root / f"data/plots/finetune/{key}.png"
        save_figure(_curve_plot(history, skill), plot)
        run.log_artifact(plot)


if __name__ == "__main__":
    run_main(main)
