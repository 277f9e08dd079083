"""The `device` param on CUDA: one training step of every model family, PPO over the denoising chain in the state
imagination and against real envs, checkpoints that load on the CPU, and CPU and CUDA forward passes that agree."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from diwa.config import (ClassifierConfig, FinetuneConfig, ImaginationConfig, LanguageConfig, PolicyConfig,
                         WorldModelConfig)
from diwa.data.sequences import SequenceSampler
from diwa.imagination import build_imagination
from diwa.language.planner import LatentPlanner
from diwa.language.train import InstructionSampler, load_planner, plan_windows, planner_checkpoint, train_planner
from diwa.policy import build_policy, load_policy, policy_checkpoint, train_policy
from diwa.reward import (build_classifier, build_dataset, classifier_checkpoint, load_classifier,
                         predict_probabilities, train_classifier)
from diwa.rl.finetune import finetune
from diwa.rl.ppo import DiffusionPPO
from diwa.world_model.dynamics import (ChunkDynamics, DynamicsEnsemble, dynamics_checkpoint, forecast_errors,
                                       load_dynamics, train_chunk_dynamics)
from diwa.world_model.evaluate import filtering_errors, open_loop_errors
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import (WorldModelTrainer, build_world_model, fit_normalizers, load_world_model,
                                    model_checkpoint)
from test_world_model import _episodes  # episodes of a point moved by its actions

if not torch.cuda.is_available():  # one skip line for the module, not one per test
    pytest.skip("no CUDA device here (torch.cuda.is_available() is False): the GPU path runs where one exists",
                allow_module_level=True)

DEVICE = torch.device("cuda")
TINY_WM = WorldModelConfig(deter=16, stoch=4, classes=4, hidden=16, batch=4, seq_len=8, steps=10)
POLICY = {"hidden": [32, 32], "time_dim": 16, "denoising_steps": 6, "chunk": 2, "execute": 2, "epochs": 1,
          "batch": 32, "ema_start_epoch": 0, "unet_dims": [16, 32], "transformer_dim": 16, "transformer_heads": 2,
          "transformer_layers": 1}
FINETUNE = FinetuneConfig(envs=4, steps_per_iter=3, max_episode_steps=4, iterations=2, critic_warmup_iters=1,
                          ft_denoising_steps=3, critic_hidden=[16], minibatch=8, update_epochs=2)


def _on_device(module: torch.nn.Module) -> bool:
    return all(t.device.type == DEVICE.type for t in [*module.parameters(), *module.buffers()])


def _on_cpu(checkpoint: object) -> bool:
    """Every tensor of a checkpoint (nested dicts and lists) is on the CPU."""
    if isinstance(checkpoint, torch.Tensor):
        return checkpoint.device.type == "cpu"
    values = checkpoint.values() if isinstance(checkpoint, dict) else checkpoint if isinstance(checkpoint, list) else []
    return all(_on_cpu(v) for v in values)


def _policy(backbone: str, cond_dim: int, action_dim: int, obs_horizon: int = 1):
    """A tiny policy with normalisers fitted on data covering [-1, 1]."""
    cfg = PolicyConfig(backbone=backbone, obs_horizon=obs_horizon, **POLICY)
    policy = build_policy(cfg, cond_dim, action_dim, seed=0)
    gen = torch.Generator().manual_seed(1)
    policy.fit_normalizers(torch.randn(64, obs_horizon, cond_dim, generator=gen),
                           torch.rand(64, cfg.chunk, action_dim, generator=gen) * 2 - 1)
    return policy


def test_world_model_trains_and_its_checkpoint_filters_alike_on_the_cpu(tmp_path: Path) -> None:
    """A world-model step on CUDA; its checkpoint holds CPU tensors and filters as the CUDA model does."""
    torch.manual_seed(0)
    episodes = _episodes()
    model = build_world_model({"proprio": (2,), "scene": (3,)}, 2, TINY_WM)
    fit_normalizers(model, episodes)
    trainer = WorldModelTrainer(model, TINY_WM, DEVICE)
    terms = trainer.train_step(SequenceSampler(episodes, 8, np.random.default_rng(0)).sample(4))
    assert math.isfinite(terms["loss"]) and _on_device(model)
    assert filtering_errors(model, episodes[:2], device=DEVICE)["proprio"]["later_frames"] >= 0
    open_loop = open_loop_errors(model, episodes, context=4, horizons=[1, 2], windows=2, rng=np.random.default_rng(0),
                                 device=DEVICE, samples=2)
    assert all(math.isfinite(e) for e in open_loop["scene"]["model_error"])
    torch.save(model_checkpoint(model, TINY_WM, 2), tmp_path / "wm.pt")
    assert _on_cpu(torch.load(tmp_path / "wm.pt", weights_only=True))  # no map_location needed
    on_cpu, _ = load_world_model(str(tmp_path / "wm.pt"), "cpu")
    obs, actions = episodes[0].obs, episodes[0].actions
    np.testing.assert_allclose(Featurizer(on_cpu).filter(obs, actions), Featurizer(model, DEVICE).filter(obs, actions),
                               atol=1e-4)


def test_dynamics_train_on_the_device_and_predict_alike_from_a_cpu_checkpoint(tmp_path: Path) -> None:
    """train_chunk_dynamics on CUDA; forecast errors, a CPU checkpoint and the same predictions on the CPU."""
    rng = np.random.default_rng(0)
    states = [np.cumsum(rng.normal(size=(25, 3)), 0).astype(np.float32) for _ in range(5)]
    actions = [rng.normal(size=(24, 2)).astype(np.float32) for _ in range(5)]
    losses: list[float] = []
    members = [train_chunk_dynamics(states[:4], actions[:4], 2, steps=5, batch=16, hidden=16, layers=2, seed=seed,
                                    periods=[0.5], device=DEVICE, on_step=lambda step, loss: losses.append(loss))
               for seed in (0, 1)]
    ensemble = DynamicsEnsemble(members)
    assert all(math.isfinite(v) for v in losses) and _on_device(ensemble)
    errors = forecast_errors(ensemble, states[4:], actions[4:], {"x": slice(0, 3)}, np.ones(3), 2)
    assert all(math.isfinite(e) for e in errors["x"]["model_error"])
    torch.save(dynamics_checkpoint(ensemble, ["x"]), tmp_path / "dyn.pt")
    assert _on_cpu(torch.load(tmp_path / "dyn.pt", weights_only=True))
    on_cpu, _ = load_dynamics(str(tmp_path / "dyn.pt"), "cpu")
    start, chunk = torch.randn(8, 3), torch.randn(8, 2, 2)
    with torch.no_grad():
        torch.testing.assert_close(on_cpu(start, chunk), ensemble(start.to(DEVICE), chunk.to(DEVICE)).cpu(),
                                   atol=1e-4, rtol=1e-4)


def test_classifier_trains_on_the_device_and_scores_alike_on_the_cpu() -> None:
    """A few classifier steps on CUDA: finite losses, weights on CUDA, the same probabilities from a CPU copy."""
    rng = np.random.default_rng(0)
    success = [rng.random(20) < 0.3 for _ in range(6)]
    feats = [(np.where(s[:, None], 0.6, -0.6) + rng.normal(size=(20, 8))).astype(np.float32) for s in success]
    train, val = build_dataset(feats[:4], success[:4], feats[4:], success[4:], np.random.default_rng(0))
    cfg = ClassifierConfig(embed=[16], head=[16], embed_dim=8, steps=5, batch=16, decoded_keys=None,
                           condition_on_start=False)
    model = build_classifier(8, cfg)
    summary = train_classifier(model, train, cfg, seed=0, device=DEVICE)
    assert math.isfinite(summary["loss_final"]) and _on_device(model)
    on_cpu, _ = load_classifier(classifier_checkpoint(model, cfg, 8), "cpu")
    torch.testing.assert_close(predict_probabilities(on_cpu, val.feats), predict_probabilities(model, val.feats),
                               atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("backbone", ["mlp", "unet1d", "transformer", "gaussian"])
def test_policy_trains_on_the_device_and_samples_alike_on_the_cpu(backbone: str,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """One epoch of behaviour cloning on CUDA; the CPU copy of its checkpoint samples the same DDIM chunks."""
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)  # unet1d's convolutions in full float32
    gen = torch.Generator().manual_seed(0)
    cond, actions = torch.randn(64, 1, 6, generator=gen), torch.rand(64, 2, 3, generator=gen) * 2 - 1
    policy = build_policy(PolicyConfig(backbone=backbone, **POLICY), 6, 3, seed=0)
    summary = train_policy(policy, cond.numpy(), actions.numpy(), policy.cfg, seed=0, device=DEVICE)
    assert math.isfinite(summary["final_loss"]) and _on_device(policy)
    assert policy.act(cond[:4].numpy()).shape == (4, 2, 3)
    on_cpu = load_policy(policy_checkpoint(policy, policy.cfg, 6, 3), "cpu")
    sample = {"ddim_steps": 3} if backbone != "gaussian" else {}  # noise drawn on a CPU generator: the same on both
    torch.testing.assert_close(policy.sample(cond[:8], generator=torch.Generator().manual_seed(1), **sample).cpu(),
                               on_cpu.sample(cond[:8], generator=torch.Generator().manual_seed(1), **sample),
                               atol=1e-4, rtol=1e-4)


def test_ppo_over_the_denoising_chain_runs_in_the_state_imagination_on_the_device(tmp_path: Path) -> None:
    """finetune in the state imagination built on CUDA (classifier reward, dynamics ensemble, support)."""
    torch.manual_seed(0)
    model = build_world_model({"proprio": (3,), "scene": (2,)}, 2, TINY_WM).to(DEVICE).requires_grad_(False)
    feat_dim = model.rssm.feat_dim
    cfg = ClassifierConfig(embed=[8], head=[8], embed_dim=4, decoded_keys=None, condition_on_start=False)
    torch.save(classifier_checkpoint(build_classifier(feat_dim, cfg), cfg, feat_dim), tmp_path / "reward.pt")
    ensemble = DynamicsEnsemble([ChunkDynamics(5, 2, 2, hidden=8, layers=1) for _ in range(2)])
    torch.save(dynamics_checkpoint(ensemble, ["proprio", "scene"]), tmp_path / "dynamics.pt")
    imagination = build_imagination(ImaginationConfig(), model, success=lambda start, now: bool(now[0] > start[0]),
                                    classifier_path=str(tmp_path / "reward.pt"),
                                    dynamics_path=str(tmp_path / "dynamics.pt"), execute=2, obs_horizon=1,
                                    device=DEVICE, success_positions=np.zeros((1, 3), np.float32))
    starts = model.rssm.initial(3, DEVICE).features() + 0.1 * torch.randn(3, feat_dim, device=DEVICE)
    env = imagination.env(starts, torch.zeros(3, 5, device=DEVICE), num_envs=FINETUNE.envs,
                          max_episode_steps=FINETUNE.max_episode_steps, generator=torch.Generator().manual_seed(0))
    ppo = DiffusionPPO(_policy("mlp", feat_dim, 2), FINETUNE, DEVICE)
    before = [p.detach().clone() for p in ppo.policy.net.parameters()]
    history = finetune(ppo, env, FINETUNE, execute=2, seed=0)
    assert [row["actor_updated"] for row in history] == [0.0, 1.0]
    assert math.isfinite(history[-1]["value_loss"]) and math.isfinite(history[-1]["policy_loss"])
    assert _on_device(ppo.policy) and _on_device(ppo.critic)
    assert any(not torch.equal(p, q) for p, q in zip(ppo.policy.net.parameters(), before))


def test_online_ppo_steps_cpu_simulators_and_returns_its_tensors_on_the_device() -> None:
    """RealEnvBatch keeps the simulators on the CPU and hands PPO its steps on CUDA; finetune runs against it."""
    from diwa.envs.playtable import PlayTableEnv
    from diwa.rl.online import RealEnvBatch

    torch.manual_seed(0)
    featurizer = Featurizer(build_world_model({"proprio": (8,), "scene": (6,)}, 7, TINY_WM), DEVICE)
    envs = [PlayTableEnv(obs_keys=("proprio", "scene")) for _ in range(2)]
    batch = RealEnvBatch(envs, featurizer, skill="turn_on_led", max_episode_steps=4, obs_horizon=2, seed=3)
    assert batch.reset().device.type == DEVICE.type
    out = batch.step(torch.zeros(2, 2, 7, device=DEVICE))
    assert {getattr(out, k).device.type for k in ("obs", "final_obs", "reward", "success_prob", "terminated",
                                                   "truncated")} == {DEVICE.type}
    cfg = FINETUNE.model_copy(update={"envs": 2})
    ppo = DiffusionPPO(_policy("mlp", featurizer.feat_dim, 7, obs_horizon=2), cfg, DEVICE)
    history = finetune(ppo, batch, cfg, execute=2, seed=0)
    assert math.isfinite(history[-1]["value_loss"]) and batch.env_steps > 0


def test_planner_trains_on_the_device_and_its_checkpoint_loads_on_the_cpu() -> None:
    """One planner epoch on CUDA; plans sampled there, its checkpoint rebuilt on the CPU."""
    rng = np.random.default_rng(0)
    episodes = [(i % 2, rng.normal(size=(7, 6)).astype(np.float32), rng.uniform(-1, 1, (6, 2)).astype(np.float32))
                for i in range(8)]
    tokens, mask = torch.randn(2, 3, 8), torch.ones(2, 3, dtype=torch.bool)
    cfg = LanguageConfig(horizon=4, execute=2, plan_state_dim=3, model_dim=16, text_dim=16, heads=2, time_dim=8,
                         denoising_steps=4, ddim_steps=2, epochs=1, batch=16)
    torch.manual_seed(0)
    planner = LatentPlanner(cfg, feature_dim=6, action_dim=2, token_dim=8)
    sampler = InstructionSampler(tokens.to(DEVICE), mask.to(DEVICE), [[0], [1]])
    summary = train_planner(planner, plan_windows(episodes, 4), sampler, cfg, seed=0, device=DEVICE)
    assert math.isfinite(summary["final_loss"]) and _on_device(planner)
    chunk = planner.bind(tokens.to(DEVICE), mask.to(DEVICE))(np.zeros((2, 1, 6), np.float32))
    assert chunk.shape == (2, 4, 2) and np.isfinite(chunk).all()
    checkpoint = planner_checkpoint(planner, ["a", "b"])
    assert _on_cpu(checkpoint)
    on_cpu, skills = load_planner(checkpoint, "cpu")
    assert skills == ["a", "b"] and on_cpu.device.type == "cpu"
