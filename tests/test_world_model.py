"""World model: RSSM shapes, sequence sampling, training signal, featurizer consistency, checkpoints, vision."""
from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from diwa.config import WorldModelConfig
from diwa.data.hdf5 import Episode
from diwa.data.sequences import SequenceSampler, split_episodes
from diwa.world_model.dynamics import (ChunkDynamics, DynamicsEnsemble, dynamics_checkpoint, forecast_errors,
                           load_dynamics, train_chunk_dynamics)
from diwa.world_model.evaluate import filtering_errors, open_loop_errors, predict_open_loop
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.rssm import WorldModel
from diwa.world_model.train import (WorldModelTrainer, build_world_model, fit_normalizers, load_world_model,
                                    model_checkpoint)

TINY = WorldModelConfig(deter=32, stoch=4, classes=4, hidden=32, cnn_depth=4, batch=4, seq_len=8, steps=10)


def _episodes(n: int = 4, length: int = 30, images: bool = False, seed: int = 0) -> list[Episode]:
    """Episodes of a point that moves by its actions; 'scene' holds the episode id (constant)."""
    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(n):
        actions = rng.uniform(-1, 1, (length, 2)).astype(np.float32)
        pos = np.cumsum(np.vstack([np.zeros((1, 2)), 0.1 * actions[:-1]]), 0).astype(np.float32)
        obs = {"proprio": pos, "scene": np.full((length, 3), i, np.float32)}
        if images:
            obs["rgb_static"] = rng.integers(0, 255, (length, 32, 32, 3), dtype=np.uint8)
        episodes.append(Episode(obs=obs, actions=actions, states=np.zeros((length, 1))))
    return episodes


def test_sequences_never_cross_episode_boundaries() -> None:
    sampler = SequenceSampler(_episodes(n=5, length=12), seq_len=10, rng=np.random.default_rng(0), reset_prob=0.1)
    batch = sampler.sample(64)
    assert batch.obs["scene"].shape == (64, 10, 3) and batch.actions.shape == (64, 10, 2)
    ids = batch.obs["scene"][..., 0]
    assert (ids == ids[:, :1]).all()  # one episode per window
    assert batch.is_first[:, 0].all() and batch.is_first[:, 1:].any()
    with pytest.raises(ValueError, match="no episode has 40 frames"):
        SequenceSampler(_episodes(length=12), seq_len=40, rng=np.random.default_rng(0))


def test_split_holds_out_episodes() -> None:
    train, val = split_episodes(10, 0.2, np.random.default_rng(0))
    assert len(val) == 2 and not set(train) & set(val) and sorted(train + val) == list(range(10))


def test_rssm_shapes_and_imagination() -> None:
    model = build_world_model({"proprio": (2,), "scene": (3,)}, 2, TINY)
    obs = {"proprio": torch.zeros(3, 5, 2), "scene": torch.zeros(3, 5, 3)}
    is_first = torch.zeros(3, 5, dtype=torch.bool)
    is_first[:, 0] = True
    post, prior = model.rssm.observe(model.embed(obs), torch.zeros(3, 5, 2), is_first)
    assert post.features().shape == (3, 5, 32 + 16) and prior.logits.shape == (3, 5, 4, 4)
    z = post.z.reshape(3, 5, 4, 4)
    assert torch.allclose(z.sum(-1), torch.ones(3, 5, 4))  # one-hot per latent
    imagined = model.rssm.imagine(model.rssm.split_features(post.features()[:, -1]), torch.zeros(3, 7, 2))
    assert imagined.features().shape == (3, 7, 48)
    assert model.decode(imagined.features())["scene"].shape == (3, 7, 3)


def test_training_reduces_loss_and_resumes_from_state_dict() -> None:
    torch.manual_seed(0)
    episodes = _episodes()
    model = build_world_model({"proprio": (2,), "scene": (3,)}, 2, TINY.model_copy(update={"lr": 3e-3}))
    fit_normalizers(model, episodes)
    trainer = WorldModelTrainer(model, TINY.model_copy(update={"lr": 3e-3}), torch.device("cpu"))
    sampler = SequenceSampler(episodes, 8, np.random.default_rng(0))
    first = np.mean([trainer.train_step(sampler.sample(8))["loss"] for _ in range(5)])
    for _ in range(150):
        trainer.train_step(sampler.sample(8))
    last = np.mean([trainer.train_step(sampler.sample(8))["loss"] for _ in range(5)])
    assert last < 0.5 * first
    buffer = io.BytesIO()
    torch.save(trainer.state_dict(), buffer)  # a copy, as a resumed stage reads it from its checkpoint file
    buffer.seek(0)
    resumed = WorldModelTrainer(build_world_model({"proprio": (2,), "scene": (3,)}, 2, TINY), TINY,
                                torch.device("cpu"))
    resumed.load_state_dict(torch.load(buffer, weights_only=True))
    assert resumed.step == trainer.step == 160
    # weights, optimizer moments and learning-rate schedule all came back: the next step is the same step
    batch = sampler.sample(8)
    torch.manual_seed(1)
    went_on = trainer.train_step(batch)
    torch.manual_seed(1)
    assert resumed.train_step(batch) == went_on
    for (name, p), q in zip(trainer.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(p, q), name


@pytest.mark.parametrize("embed_initial", [False, True])
def test_featurizer_stepwise_filtering_equals_batch_encoding(tmp_path, embed_initial: bool) -> None:
    episodes = _episodes(n=2)
    cfg = TINY.model_copy(update={"embed_initial": embed_initial})
    model = build_world_model({"proprio": (2,), "scene": (3,)}, 2, cfg)
    fit_normalizers(model, episodes)
    torch.save(model_checkpoint(model, cfg, 2), tmp_path / "wm.pt")
    loaded, _ = load_world_model(str(tmp_path / "wm.pt"))
    featurizer = Featurizer(loaded)
    demo = episodes[1]
    batch_feats = featurizer.filter(demo.obs, demo.actions)  # (T, D)
    state, prev = featurizer.initial(1), np.zeros((1, 2), np.float32)
    for t in range(demo.length):
        state, feat = featurizer.step(state, {k: v[t: t + 1] for k, v in demo.obs.items()}, prev,
                                      np.array([t == 0]))
        np.testing.assert_allclose(feat[0], batch_feats[t], atol=1e-5)
        prev = demo.actions[t: t + 1]
    both = featurizer.filter_batch({k: np.stack([e.obs[k] for e in episodes]) for k in demo.obs},
                                   np.stack([e.actions for e in episodes]))
    np.testing.assert_allclose(both[1], batch_feats, atol=1e-5)
    future = featurizer.imagine(batch_feats[:3], np.zeros((3, 4, 2), np.float32))
    assert future.shape == (3, 4, featurizer.feat_dim)


def test_embed_initial_first_state_depends_on_the_first_observation() -> None:
    obs = {"proprio": torch.randn(2, 1, 2), "scene": torch.randn(2, 1, 3)}  # two different first frames
    first = torch.ones(2, 1, dtype=torch.bool)
    for embed_initial in (False, True):
        model = build_world_model({"proprio": (2,), "scene": (3,)}, 2, TINY.model_copy(update={"embed_initial": embed_initial}))
        post, prior = model.rssm.observe(model.embed(obs), torch.zeros(2, 1, 2), first, sample=False)
        same_h = torch.allclose(post.h[0, 0], post.h[1, 0])
        assert same_h != embed_initial  # zeros: one h for every first frame; embed: h carries the frame
    with pytest.raises(RuntimeError):  # a zeros-start checkpoint has no initial_net weights to load into
        build_world_model({"proprio": (2,), "scene": (3,)}, 2, TINY.model_copy(update={"embed_initial": True})
                          ).load_state_dict(build_world_model({"proprio": (2,), "scene": (3,)}, 2,
                                                              TINY.model_copy(update={"embed_initial": False})).state_dict())


def _model_and_batch() -> tuple[WorldModel, tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]]:
    """A tiny model with fitted normalisers and one batch of 4 sequences of 8 frames: (obs, actions, is_first)."""
    episodes = _episodes(n=2)
    model = build_world_model({"proprio": (2,), "scene": (3,)}, 2, TINY)
    fit_normalizers(model, episodes)
    batch = SequenceSampler(episodes, 8, np.random.default_rng(0)).sample(4)
    obs = {k: torch.from_numpy(v) for k, v in batch.obs.items()}
    return model, (obs, torch.from_numpy(batch.actions), torch.from_numpy(batch.is_first))


def test_recon_scale_weights_the_reconstruction_terms() -> None:
    model, args = _model_and_batch()
    losses = []
    for scale in (1.0, 10.0):
        torch.manual_seed(0)  # the same latent draws
        loss, terms, _ = model.loss(*args, kl_balance=0.8, kl_scale=0.5, free_nats=0.0, recon_scale=scale)
        losses.append((loss, terms["recon_proprio"] + terms["recon_scene"]))
    (loss1, recon), (loss10, _) = losses
    torch.testing.assert_close(loss10 - loss1, 9.0 * recon)


def test_filtering_errors_split_first_frame_from_later_frames() -> None:
    episodes = _episodes(n=2, length=20)
    model = build_world_model({"proprio": (2,), "scene": (3,)}, 2, TINY)
    fit_normalizers(model, episodes)
    errors = filtering_errors(model, episodes, device=torch.device("cpu"))
    assert set(errors) == {"proprio", "scene"}
    assert all(set(e) == {"first_frame", "later_frames"} and min(e.values()) > 0 for e in errors.values())


def test_open_loop_reports_model_and_copy_last_errors() -> None:
    episodes = _episodes(n=2, length=40)
    model = build_world_model({"proprio": (2,), "scene": (3,)}, 2, TINY)
    fit_normalizers(model, episodes)
    errors = open_loop_errors(model, episodes, context=4, horizons=[1, 2, 8], windows=6,
                              rng=np.random.default_rng(0), device=torch.device("cpu"))
    assert set(errors) == {"proprio", "scene"}
    assert errors["scene"]["copy_last_error"] == [0.0, 0.0, 0.0]  # the scene never changes
    assert all(e > 0 for e in errors["proprio"]["copy_last_error"])  # the point moves
    assert len(errors["proprio"]["model_error"]) == 3
    assert set(errors["proprio"]) == {"model_error", "sample_error", "mode_error", "copy_last_error"}


def test_open_loop_point_forecast_is_the_mean_of_sampled_futures() -> None:
    episodes = _episodes(n=2, length=40)
    model = build_world_model({"proprio": (2,), "scene": (3,)}, 2, TINY)
    fit_normalizers(model, episodes)
    picks = [(0, 3), (1, 10)]
    kwargs = {"context": 4, "horizon": 5, "device": torch.device("cpu")}
    torch.manual_seed(0)
    _, mean3 = predict_open_loop(model, episodes, picks, samples=3, **kwargs)
    torch.manual_seed(0)  # the same draws, one future at a time: (samples*N) rows are sample-major
    obs, one = predict_open_loop(model, episodes, picks * 3, samples=1, **kwargs)
    torch.testing.assert_close(mean3["proprio"], one["proprio"].view(3, 2, 5, 2).mean(0), atol=1e-5, rtol=1e-5)
    _, mode_a = predict_open_loop(model, episodes, picks, samples=0, **kwargs)
    _, mode_b = predict_open_loop(model, episodes, picks, samples=0, **kwargs)
    torch.testing.assert_close(mode_a["scene"], mode_b["scene"])  # the modes are deterministic
    assert mean3["scene"].shape == mode_a["scene"].shape == (2, 5, 3) and obs["scene"].shape == (6, 9, 3)


def test_vision_variant_trains_and_featurizes() -> None:
    episodes = _episodes(n=2, images=True)
    shapes = {"proprio": (2,), "rgb_static": (32, 32, 3)}
    for e in episodes:
        e.obs.pop("scene")
    model = build_world_model(shapes, 2, TINY)
    fit_normalizers(model, episodes)
    trainer = WorldModelTrainer(model, TINY, torch.device("cpu"))
    terms = trainer.train_step(SequenceSampler(episodes, 8, np.random.default_rng(0)).sample(2))
    assert np.isfinite(terms["recon_rgb_static"])
    feats = Featurizer(model).filter(episodes[0].obs, episodes[0].actions)
    assert feats.shape == (30, 48)
    decoded = Featurizer(model).decode(feats[:2])
    assert decoded["rgb_static"].shape == (2, 32, 32, 3)


def test_chunk_dynamics_learns_a_toy_system_forecasts_it_and_round_trips(tmp_path) -> None:
    rng = np.random.default_rng(0)

    def episode(length: int = 40) -> tuple[np.ndarray, np.ndarray]:  # a point pushed by its action inside walls
        actions = rng.uniform(-1, 1, (length, 1)).astype(np.float32)  # at +-0.5; one dim static
        pos = [0.0]
        for a in actions[:-1, 0]:
            pos.append(float(np.clip(pos[-1] + 0.1 * a, -0.5, 0.5)))
        return np.stack([pos, np.full(length, 0.5)], 1).astype(np.float32), actions

    train = [episode() for _ in range(30)]
    held_out = [episode() for _ in range(5)]
    torch.manual_seed(0)
    model = train_chunk_dynamics([s for s, _ in train], [a for _, a in train], 2, steps=300, batch=128, hidden=32,
                                 layers=2)
    errors = forecast_errors(model, [s for s, _ in held_out], [a for _, a in held_out],
                             {"point": slice(0, 1), "static": slice(1, 2)}, np.array([0.1, 1.0]), chunks=3)
    point = errors["point"]
    assert len(point["model_error"]) == len(point["copy_last_error"]) == 3
    assert all(m < 0.2 * c for m, c in zip(point["model_error"], point["copy_last_error"]))  # it learnt the push
    assert point["copy_last_error"][0] < point["copy_last_error"][-1]  # the baseline degrades with horizon
    assert errors["static"]["copy_last_error"] == [0.0, 0.0, 0.0]
    top = float(np.concatenate([s for s, _ in train])[:, 0].max())
    with torch.no_grad():  # as imagination runs it
        pushed = model(torch.tensor([[top, 0.5]]), torch.full((1, 2, 1), 5.0))  # shoved into the wall, harder than seen
    assert float(pushed[..., 0].max()) <= top  # the forecast stays inside the training range
    torch.save(dynamics_checkpoint(model, ["point"]), tmp_path / "dyn.pt")
    loaded, keys = load_dynamics(str(tmp_path / "dyn.pt"))
    state, actions = torch.zeros(4, 2), torch.ones(4, 2, 1)
    assert keys == ["point"] and loaded(state, actions).shape == (4, 2, 2)
    torch.testing.assert_close(loaded(state, actions), model(state, actions))


def _button_episodes(n: int, rng: np.random.Generator, length: int = 30) -> list[tuple[np.ndarray, np.ndarray]]:
    """The end effector jumps to a random x in [-10, 10] cm every frame; the lamp is lit in the frame after it
    was within 0.75 cm of a button at x = 2 cm. State (x, y, z, lamp), no actions."""
    out = []
    for _ in range(n):
        x = rng.uniform(-0.1, 0.1, length).astype(np.float32)
        lit = np.concatenate([[0.0], np.abs(x[:-1] - 0.02) < 0.0075]).astype(np.float32)
        out.append((np.stack([x, 0 * x, 0 * x, lit], 1), np.zeros((length, 1), np.float32)))
    return out


def test_fourier_features_let_the_dynamics_see_a_centimetre_button(tmp_path) -> None:
    rng = np.random.default_rng(0)
    train, test = _button_episodes(200, rng), _button_episodes(50, rng)
    state = torch.as_tensor(np.concatenate([s[:-1] for s, _ in test]))  # (N, 4)
    lit = torch.as_tensor(np.concatenate([s[1:, 3] for s, _ in test])) > 0.5  # (N,)
    recall = {}
    for periods in [(), (0.01, 0.02, 0.04, 0.08, 0.16)]:
        model = train_chunk_dynamics([s for s, _ in train], [a for _, a in train], 1, steps=500, batch=256,
                                     hidden=32, layers=2, periods=periods, position=0)
        with torch.no_grad():
            recall[periods] = float((model(state, torch.zeros(len(state), 1, 1))[lit, 0, 3] > 0.5).float().mean())
    assert recall[()] < 0.3  # raw coordinates: the MLP smooths the 1.5 cm button away
    assert recall[(0.01, 0.02, 0.04, 0.08, 0.16)] > 0.8
    torch.save(dynamics_checkpoint(model, ["point"]), tmp_path / "dyn.pt")
    loaded, _ = load_dynamics(str(tmp_path / "dyn.pt"))
    assert loaded.periods == [0.01, 0.02, 0.04, 0.08, 0.16]
    torch.testing.assert_close(loaded(state, torch.zeros(len(state), 1, 1)), model(state, torch.zeros(len(state), 1, 1)))
    with pytest.raises(ValueError, match="periods"):
        ChunkDynamics(4, 1, 1, periods=[0.0])
    with pytest.raises(ValueError, match="position"):
        ChunkDynamics(4, 1, 1, periods=[0.01], position=2)


def _constant_step_dynamics(step: float) -> ChunkDynamics:
    """A ChunkDynamics (state 2, chunk 2, action 1) whose every frame moves every dim by `step` per action."""
    model = ChunkDynamics(2, 2, 1, hidden=8, layers=1)
    with torch.no_grad():
        model.net[-1].weight.zero_()
        model.net[-1].bias.zero_()
        model.d_mean.copy_(torch.tensor([step, step, 2 * step, 2 * step]))
    return model.eval()


def test_dynamics_ensemble_steps_each_env_with_its_member_and_round_trips(tmp_path) -> None:
    up, down = _constant_step_dynamics(1.0), _constant_step_dynamics(-1.0)
    ensemble = DynamicsEnsemble([up, down])
    state, actions = torch.zeros(3, 2), torch.zeros(3, 2, 1)
    with torch.no_grad():
        frames = ensemble(state, actions, torch.tensor([0, 1, 0]))  # (3, 2, 2)
        assert frames[:, -1, 0].tolist() == [2.0, -2.0, 2.0]  # env 1 from the member going down
        torch.testing.assert_close(ensemble(state, actions), torch.zeros(3, 2, 2))  # no member: their mean
        assert ensemble.rollout(state, torch.zeros(3, 4, 1)).shape == (3, 4, 2)
    drawn = ensemble.draw_member(1000, torch.Generator().manual_seed(0))
    assert set(drawn.tolist()) == {0, 1} and abs(float(drawn.float().mean()) - 0.5) < 0.05
    torch.save(dynamics_checkpoint(ensemble, ["point"]), tmp_path / "ensemble.pt")
    loaded, keys = load_dynamics(str(tmp_path / "ensemble.pt"))
    assert keys == ["point"] and isinstance(loaded, DynamicsEnsemble) and len(loaded) == 2
    with torch.no_grad():
        torch.testing.assert_close(loaded(state, actions, torch.tensor([1, 1, 0])),
                                   ensemble(state, actions, torch.tensor([1, 1, 0])))
    with pytest.raises(ValueError, match="disagree"):
        DynamicsEnsemble([up, ChunkDynamics(3, 2, 1, hidden=8, layers=1)])
