"""Benchmark: world-model training throughput and imagination speed at the default (or given) sizes.

    python -m bench.world_model [--params params.yaml] [--steps N] [--images]

Prints training sequence-steps per second (batch x seq_len frames per gradient step) and
imagination latent steps per second (prior steps x batch) at batch 50 and 1024. With --images
the model also encodes/decodes two 64x64 cameras (the vision variant). Not a test.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from diwa.config import load_stage_params, resolve_device
from diwa.data.hdf5 import Episode
from diwa.data.sequences import SequenceSampler
from diwa.envs.playtable import PROPRIO_DIM, SCENE_DIM
from diwa.world_model.train import WorldModelTrainer, build_world_model


def _fake_episodes(images: bool, size: int, length: int = 200, n: int = 4) -> list[Episode]:
    rng = np.random.default_rng(0)
    eps = []
    for _ in range(n):
        obs = {"proprio": rng.standard_normal((length, PROPRIO_DIM)).astype(np.float32),
               "scene": rng.standard_normal((length, SCENE_DIM)).astype(np.float32)}
        if images:
            obs["rgb_static"] = rng.integers(0, 255, (length, size, size, 3), dtype=np.uint8)
            obs["rgb_gripper"] = rng.integers(0, 255, (length, size, size, 3), dtype=np.uint8)
        eps.append(Episode(obs=obs, actions=rng.uniform(-1, 1, (length, 7)).astype(np.float32),
                           states=np.zeros((length, 1))))
    return eps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--steps", type=int, default=20, help="gradient steps to time")
    parser.add_argument("--images", action="store_true", help="add two RGB cameras (vision variant)")
    args = parser.parse_args()
    params = load_stage_params(args.params, ["env", "world_model"])
    cfg, device = params.world_model, resolve_device(params.device, params.matmul_precision)
    episodes = _fake_episodes(args.images, params.env.image_size)
    model = build_world_model({k: v.shape[1:] for k, v in episodes[0].obs.items()}, 7, cfg)
    trainer = WorldModelTrainer(model, cfg, device)
    sampler = SequenceSampler(episodes, cfg.seq_len, np.random.default_rng(0))
    batches = [sampler.sample(cfg.batch) for _ in range(args.steps + 2)]
    for b in batches[:2]:
        trainer.train_step(b)  # warm-up
    start = time.perf_counter()
    for b in batches[2:]:
        trainer.train_step(b)
    train_time = time.perf_counter() - start
    print(f"device {device}, torch threads {torch.get_num_threads()}, modalities {sorted(episodes[0].obs)}")
    print(f"model: deter {cfg.deter}, latents {cfg.stoch}x{cfg.classes}, hidden {cfg.hidden}, "
          f"{sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters")
    print(f"training: batch {cfg.batch} x seq {cfg.seq_len}: {args.steps / train_time:.2f} grad steps/s, "
          f"{args.steps * cfg.batch * cfg.seq_len / train_time:.0f} sequence-steps/s, "
          f"{1000 * train_time / args.steps:.0f} ms per step")
    model.eval()
    horizon = 16
    for batch in (50, 1024):
        state = model.rssm.initial(batch, device)
        actions = torch.zeros(batch, horizon, 7, device=device)
        with torch.inference_mode():
            model.rssm.imagine(state, actions[:, :2])
            start = time.perf_counter()
            model.rssm.imagine(state, actions)
            elapsed = time.perf_counter() - start
        print(f"imagination at batch {batch:4d}: {batch * horizon / elapsed:10.0f} latent steps/s "
              f"({1000 * elapsed / horizon:.2f} ms per step of the whole batch)")


if __name__ == "__main__":
    main()
