"""Benchmark: imagined env steps per second with the whole denoising chain, against the machine's matmul rate.

    python -m bench.imagination [--params params.yaml] [--envs 50 1024] [--paths state rssm] [--iters N] [--threads N]
                                [--profile N]

Untrained models at the params' sizes (world model on proprio + scene, action dim 7; diffusion
policy conditioned on the world model's features; success classifier), normalisers fitted on
features the untrained prior itself imagines. One decision is what the fine-tuning loop does per
chunk step minus the critic: `DiffusionPPO.sample` (K denoising steps, K-K' by the frozen base and
K' by the tuned copy) and the imagined env's step on the first `execute` actions: `state` (the default
imagination, StateDreamEnv: the dynamics MLP at the params' sizes predicts the chunk, each frame is
filtered by the RSSM posterior, the classifier and the success support, then resets) and `rssm`
(DreamEnv: that many prior steps, then the classifier, then resets). Per env count it prints decisions/s, imagined env steps/s
(decisions x execute x envs), the FLOPs of one decision (counted by torch's FlopCounterMode, i.e.
2 x multiply-accumulates of the matmuls actually run, GRU cells included; a hand count from the
Linear/GRUCell shapes is printed beside it as a check), the achieved FLOP/s, and that rate as a
fraction of float32 torch.mm measured in the same run: a workload-sized (envs x 512) @ (512 x 256)
and a 1024^3 one (peak: the best of one measurement before the rows and one after each).
`--mish torch` times the same loop with torch's F.mish in place of diwa's mish (diwa.policy.backbones, the DAG's: x*n/(n+2),
n = e^x(e^x+2), one exp instead of torch's exp, log1p and tanh): the before of that change. Not a test.
"""
from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from diwa.config import load_stage_params, resolve_device
from diwa.envs.playtable import PROPRIO_DIM, SCENE_DIM
from diwa.imagination import DreamEnv, StateDreamEnv
from diwa.imagination.support import SuccessSupport
from diwa.policy import build_policy
from diwa.policy.backbones import Mish
from diwa.reward.classifier import build_classifier, classifier_reward, decoded_view
from diwa.rl.ppo import DiffusionPPO
from diwa.world_model.dynamics import ChunkDynamics
from diwa.world_model.train import build_world_model

ACTION_DIM = 7


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _rate(fn: Callable[[], object], device: torch.device, min_seconds: float = 0.3, min_calls: int = 3) -> float:
    """Calls per second of fn (after one warm-up), timed over at least min_seconds and min_calls."""
    fn()
    _sync(device)
    calls, start = 0, time.perf_counter()
    while True:
        fn()
        calls += 1
        if calls >= min_calls:
            _sync(device)
            elapsed = time.perf_counter() - start
            if elapsed >= min_seconds:
                return calls / elapsed


def _mm_gflops(m: int, k: int, n: int, device: torch.device) -> float:
    """float32 torch.mm (m x k) @ (k x n) in GFLOP/s (2mkn FLOPs per call)."""
    a, b = torch.randn(m, k, device=device), torch.randn(k, n, device=device)
    out = torch.empty(m, n, device=device)
    with torch.inference_mode():
        return 2 * m * k * n * _rate(lambda: torch.mm(a, b, out=out), device) / 1e9


class _HandCount:
    """Forward hooks on every Linear and GRUCell of the given modules, summing 2 x their multiply-accumulates."""

    def __init__(self, modules: list[nn.Module]) -> None:
        self.flops = 0
        self.handles = [m.register_forward_hook(self._hook) for root in modules for m in root.modules()
                        if isinstance(m, (nn.Linear, nn.GRUCell))]

    def _hook(self, module: nn.Module, inputs: tuple[torch.Tensor, ...], output: object) -> None:
        x = inputs[0]
        rows = x.numel() // x.shape[-1]
        if isinstance(module, nn.Linear):
            macs = rows * module.in_features * module.out_features
        else:  # three gates, each an input and a hidden matmul
            macs = rows * 3 * module.hidden_size * (module.input_size + module.hidden_size)
        self.flops += 2 * macs

    def remove(self) -> None:
        for h in self.handles:
            h.remove()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--envs", type=int, nargs="+", default=[50, 1024], help="imagined envs in parallel")
    parser.add_argument("--paths", nargs="+", choices=["state", "rssm"], default=["state", "rssm"],
                        help="imagination paths timed: state (the default, StateDreamEnv) and rssm (the prior)")
    parser.add_argument("--iters", type=int, default=10, help="timed decisions per env count")
    parser.add_argument("--warmup", type=int, default=2, help="untimed decisions first")
    parser.add_argument("--profile", type=int, default=0, metavar="N",
                        help="after the rows, the N torch ops with the most self CPU time per row (torch.profiler "
                             "over two more decisions; 0: none)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (0: torch's choice); 1 by default, as intra-op threads on a shared, "
                             "loaded CPU wait on each other at every small op")
    parser.add_argument("--mish", choices=["diwa", "torch"], default="diwa",
                        help="diwa's mish (what the DAG runs) or torch's F.mish in every diwa Mish (the before)")
    parser.add_argument("--matmul-precision", choices=["params", "highest", "medium"], default="params",
                        help="float32 matmuls, for the peak and the imagination alike: params.yaml's "
                             "matmul_precision (what the DAG runs), or highest (torch's default: the before)")
    args = parser.parse_args()
    if args.mish == "torch":
        Mish.forward = lambda self, x: F.mish(x)  # this process only
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    params = load_stage_params(args.params, ["world_model", "policy", "classifier", "imagination", "finetune",
                                             "dynamics"])
    wm_cfg, pol_cfg, ft_cfg = params.world_model, params.policy, params.finetune
    precision = params.matmul_precision if args.matmul_precision == "params" else args.matmul_precision
    device = resolve_device(params.device, precision)
    torch.manual_seed(params.seed)
    wall_start = time.perf_counter()

    model = build_world_model({"proprio": (PROPRIO_DIM,), "scene": (SCENE_DIM,)}, ACTION_DIM, wm_cfg).to(device)
    model.eval().requires_grad_(False)
    for key, norm in model.normalizers.items():
        norm.fit(torch.randn(1000, model.obs_shapes[key][0], device=device))
    feat_dim = model.rssm.feat_dim
    with torch.inference_mode():  # features the untrained prior imagines: realistic h and one-hot z
        state = model.rssm.initial(256, device)
        states = model.rssm.imagine(state, torch.rand(256, 8, ACTION_DIM, device=device) * 2 - 1,
                                    sample=True)
        feats = states.features().reshape(-1, feat_dim).clone()
    with torch.inference_mode():
        seen = decoded_view(model, feats, params.classifier.decoded_keys)  # what the classifier reads
    classifier = build_classifier(seen.shape[-1], params.classifier).to(device).eval().requires_grad_(False)
    classifier.fit_normalizer(classifier.inputs(seen, seen))
    reward_fn = classifier_reward(classifier, model)
    policy = build_policy(pol_cfg, feat_dim, ACTION_DIM, seed=params.seed).to(device)
    cond = feats[torch.randperm(len(feats))[:, None].expand(-1, pol_cfg.obs_horizon)]  # (N, To, D)
    policy.fit_normalizers(cond, torch.rand(len(feats), pol_cfg.chunk, ACTION_DIM, device=device) * 2 - 1)
    ppo = DiffusionPPO(policy, ft_cfg, device)
    ppo.policy.eval()
    execute = pol_cfg.execute
    state_dim = PROPRIO_DIM + SCENE_DIM
    dynamics = ChunkDynamics(state_dim, execute, ACTION_DIM, hidden=params.dynamics.hidden,  # proprio first:
                             layers=params.dynamics.layers, periods=params.dynamics.fourier_periods,  # EE at 0
                             position=0).to(device)
    start_states = torch.rand(len(feats), state_dim, device=device)  # (N, S) paired with feats
    dynamics.fit_normalisers(start_states, torch.rand(len(feats), execute, ACTION_DIM, device=device) * 2 - 1,
                             start_states[:, None] + 0.01 * torch.randn(len(feats), execute, state_dim, device=device))
    dynamics.eval().requires_grad_(False)
    radius = params.imagination.support_radius or 0.02
    support = SuccessSupport(torch.rand(50, 3), radius, slice(0, 3))  # 50 demo successes, as demos.episodes

    n_params = {"world model": sum(p.numel() for p in model.parameters()),
                "policy": sum(p.numel() for p in policy.parameters()),
                "classifier": sum(p.numel() for p in classifier.parameters()),
                "dynamics": sum(p.numel() for p in dynamics.parameters())}
    print(f"device {device}, torch threads {torch.get_num_threads()}, float32 matmul precision "
          f"{torch.get_float32_matmul_precision()} (asked: {precision}), features D {feat_dim} "
          f"(deter {wm_cfg.deter} + {wm_cfg.stoch}x{wm_cfg.classes}), hidden {wm_cfg.hidden}")
    print(f"policy {pol_cfg.backbone} {list(pol_cfg.hidden)}, chunk {pol_cfg.chunk}x{ACTION_DIM}, execute {execute}, "
          f"K {policy.steps} (base {policy.steps - ppo.ft_steps} + tuned {ppo.ft_steps}); classifier "
          f"{list(params.classifier.embed)}->{params.classifier.embed_dim}->{list(params.classifier.head)}; params "
          + ", ".join(f"{k} {v / 1e6:.2f} M" for k, v in n_params.items()))

    peaks = [_mm_gflops(1024, 1024, 1024, device)]  # measured again after every row: the best is the peak
    rows, checks, profiles = [], [], []
    for path, envs in [(p, e) for p in args.paths for e in args.envs]:
        if path == "rssm":
            env = DreamEnv(model, reward_fn, feats, num_envs=envs,
                           max_episode_steps=ft_cfg.max_episode_steps, obs_horizon=pol_cfg.obs_horizon,
                           success_threshold=params.imagination.success_threshold,
                           generator=torch.Generator().manual_seed(params.seed))
        else:
            env = StateDreamEnv(model, dynamics, feats, start_states, num_envs=envs,
                                max_episode_steps=ft_cfg.max_episode_steps, reward_fn=reward_fn,
                                success_threshold=params.imagination.success_threshold, support=support,
                                obs_horizon=pol_cfg.obs_horizon, generator=torch.Generator().manual_seed(params.seed))
        with torch.inference_mode():
            obs = env.reset()

            def decide(o: torch.Tensor) -> torch.Tensor:
                return env.step(ppo.sample(o).actions[:, :execute]).obs

            for _ in range(args.warmup):
                obs = decide(obs)
            _sync(device)
            start = time.perf_counter()
            for _ in range(args.iters):
                obs = decide(obs)
            _sync(device)
            elapsed = time.perf_counter() - start
            hand = _HandCount([model, ppo.base, ppo.policy, classifier, dynamics])
            with FlopCounterMode(display=False) as counter:
                obs = decide(obs)
            hand.remove()
            if args.profile:
                with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
                    for _ in range(2):
                        obs = decide(obs)
                profiles.append((path, envs, prof.key_averages().table(sort_by="self_cpu_time_total",
                                                                       row_limit=args.profile)))
        flops = counter.get_total_flops()
        checks.append((path, envs, flops, hand.flops))
        mm = _mm_gflops(envs, 512, 256, device)
        rate = args.iters / elapsed
        achieved = flops * rate / 1e9
        rows.append((path, envs, rate, rate * execute * envs, flops / 1e9, achieved, mm))
        peaks.append(_mm_gflops(1024, 1024, 1024, device))
    peak = max(peaks)  # one early measurement varied 41-57 GFLOP/s at 1 thread between runs

    header = (f"{'path':>6}{'envs':>6}{'decisions/s':>13}{'env steps/s':>13}{'GFLOP/decision':>16}{'achieved GFLOP/s':>18}"
              f"{'mm(Bx512x256) GFLOP/s':>23}{'mm peak GFLOP/s':>17}{'vs peak':>9}{'vs mm(B)':>10}")
    print(header)
    print("-" * len(header))
    for path, envs, rate, steps, gflop, achieved, mm in rows:
        print(f"{path:>6}{envs:>6}{rate:>13.2f}{steps:>13.0f}{gflop:>16.4f}{achieved:>18.2f}{mm:>23.2f}{peak:>17.2f}"
              f"{achieved / peak:>9.3f}{achieved / mm:>10.3f}")
    for path, envs, flops, hand_flops in checks:
        print(f"FLOPs per decision, {path} at {envs} envs: FlopCounterMode {flops / 1e6:.2f} M, hand count from "
              f"Linear/GRUCell shapes {hand_flops / 1e6:.2f} M ({flops / envs / 1e6:.3f} M per env)")
    for path, envs, table in profiles:
        print(f"\ntorch ops by self CPU time, {path} at {envs} envs (two decisions):\n{table}")
    print(f"peak = float32 torch.mm 1024x1024x1024, the best of {len(peaks)} measurements "
          f"({min(peaks):.1f}-{peak:.1f} GFLOP/s); total wall {time.perf_counter() - wall_start:.1f} s")


if __name__ == "__main__":
    main()
