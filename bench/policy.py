"""Benchmark: diffusion-policy sampling latency per chunk (DDPM over K steps and DDIM) for the three backbones.

    python -m bench.policy [--params params.yaml] [--cond-dim 512] [--ddim 5] [--repeats 5] [--threads N]

Sizes come from the params' policy section (only the backbone is varied). Prints, per backbone and
batch (1 and 50), the median wall time of one `sample` call (one chunk for every batch element),
the time of one training step at the configured batch, and of one fine-tuning minibatch
(finetune.minibatch samples through one denoising step twice, the PPO and the BC term, then backward):
what fine-tuning a backbone costs, as PPO's update is most of it. Not a test.
"""
from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from diwa.config import PolicyConfig, load_stage_params, resolve_device
from diwa.policy import build_policy

ACTION_DIM = 7


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time (ms) of `repeats` calls of fn after one warm-up call."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def _bench(cfg: PolicyConfig, cond_dim: int, ddim: int, repeats: int, device: torch.device, minibatch: int
           ) -> tuple[float, float, float, list[tuple[int, float, float]]]:
    """Parameters (M), one training step (ms), one fine-tuning minibatch (ms) and, per batch, DDPM and DDIM
    sampling (ms per call)."""
    policy = build_policy(cfg, cond_dim, ACTION_DIM, seed=0).to(device)
    cond = torch.randn(max(cfg.batch, 50), cfg.obs_horizon, cond_dim, device=device)
    actions = torch.rand(len(cond), cfg.chunk, ACTION_DIM, device=device) * 2 - 1
    policy.fit_normalizers(cond, actions)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr)

    def train_step() -> None:
        opt.zero_grad(set_to_none=True)
        policy.loss(cond[:cfg.batch], actions[:cfg.batch]).backward()
        opt.step()

    x = torch.randn(minibatch, cfg.chunk, ACTION_DIM, device=device)
    t = torch.randint(0, cfg.denoising_steps, (minibatch,), device=device)
    c = torch.randn(minibatch, cfg.obs_horizon * cond_dim, device=device)

    def ppo_minibatch() -> None:  # PPO's log-prob and the BC term's: two passes of one step, one backward
        opt.zero_grad(set_to_none=True)
        (policy.net(x, t, c).square().mean() + policy.net(x.flip(0), t, c).square().mean()).backward()

    policy.train()
    train_ms = median_ms(train_step, repeats)
    ppo_ms = median_ms(ppo_minibatch, repeats)
    policy.eval()
    rows = []
    for batch in (1, 50):
        c = cond[:batch]
        with torch.inference_mode():
            ddpm_ms = median_ms(lambda c=c: policy.sample(c), repeats)
            ddim_ms = median_ms(lambda c=c: policy.sample(c, ddim_steps=ddim), repeats)
        rows.append((batch, ddpm_ms, ddim_ms))
    return sum(p.numel() for p in policy.parameters()) / 1e6, train_ms, ppo_ms, rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--cond-dim", type=int, default=512, help="world-model feature size D")
    parser.add_argument("--ddim", type=int, default=5, help="DDIM steps")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per cell (median reported)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    params = load_stage_params(args.params, ["policy", "finetune"])
    cfg, device, minibatch = params.policy, resolve_device(params.device, params.matmul_precision), params.finetune.minibatch
    steps = cfg.denoising_steps
    ddim = min(args.ddim, steps)
    print(f"device {device}, torch threads {torch.get_num_threads()}, cond {cfg.obs_horizon}x{args.cond_dim}, "
          f"chunk {cfg.chunk}x{ACTION_DIM}, K {steps}, DDIM {ddim}")
    header = (f"{'backbone':<12}{'params':>9}{'batch':>7}{f'DDPM {steps} ms':>13}{f'DDIM {ddim} ms':>12}"
              f"{'ms/step':>9}{f'train b{cfg.batch} ms':>15}{f'PPO mb{minibatch} ms':>16}")
    print(header)
    print("-" * len(header))
    for backbone in ("mlp", "unet1d", "transformer"):
        n_params, train_ms, ppo_ms, rows = _bench(cfg.model_copy(update={"backbone": backbone}), args.cond_dim,
                                                  ddim, args.repeats, device, minibatch)
        for batch, ddpm_ms, ddim_ms in rows:
            train, ppo = (f"{train_ms:.1f}", f"{ppo_ms:.0f}") if batch == 1 else ("", "")
            print(f"{backbone:<12}{n_params:>8.2f}M{batch:>7}{ddpm_ms:>13.2f}{ddim_ms:>12.2f}"
                  f"{ddpm_ms / steps:>9.3f}{train:>15}{ppo:>16}")

if __name__ == "__main__":
    main()
