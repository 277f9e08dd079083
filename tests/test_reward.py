"""Reward classifier: supervised NT-Xent, dataset split, class balancing, training, metrics, checkpoints."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from diwa.config import ClassifierConfig, WorldModelConfig
from diwa.reward import (BalancedSampler, auroc, build_classifier, build_dataset, classification_metrics,
                         classifier_checkpoint, classifier_reward, load_classifier, predict_probabilities,
                         supervised_nt_xent, train_classifier)
from diwa.reward.oracle import DecodedSceneOracle
from diwa.world_model.train import build_world_model

# the paper's latent classifier (the default run reads the decoded scene against the start: tests below opt in)
TINY = ClassifierConfig(embed=[32], head=[32], embed_dim=16, steps=150, batch=64, lr=3e-3, decoded_keys=None,
                        condition_on_start=False)


pytestmark = pytest.mark.usefixtures("one_thread")  # conftest.py


def _naive_supcon(emb: torch.Tensor, labels: torch.Tensor, t: float) -> float:
    """Loop-by-loop SupCon: mean over anchors with positives of -mean_p log softmax over the others."""
    z = [(e / e.norm()).tolist() for e in emb.double()]
    y = labels.tolist()
    n = len(z)

    def sim(i: int, j: int) -> float:
        return sum(a * b for a, b in zip(z[i], z[j])) / t

    losses = []
    for i in range(n):
        positives = [p for p in range(n) if p != i and y[p] == y[i]]
        if not positives:
            continue
        denom = sum(math.exp(sim(i, a)) for a in range(n) if a != i)
        losses.append(-sum(math.log(math.exp(sim(i, p)) / denom) for p in positives) / len(positives))
    return sum(losses) / len(losses) if losses else 0.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nt_xent_matches_naive_loop(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    emb = torch.randn(9, 5, generator=gen) * 3
    labels = torch.randint(0, 3, (9,), generator=gen)
    labels[0] = 7  # an anchor with no positive: skipped
    for t in (0.1, 0.5, 2.0):
        got = supervised_nt_xent(emb.double(), labels, t)
        assert got.item() == pytest.approx(_naive_supcon(emb, labels, t), rel=1e-9, abs=1e-9)


def test_nt_xent_edge_cases_are_finite() -> None:
    emb = torch.randn(4, 3, requires_grad=True)
    none = supervised_nt_xent(emb, torch.arange(4), 0.5)  # no anchor has a positive
    assert none.item() == 0.0
    none.backward()
    assert torch.equal(emb.grad, torch.zeros(4, 3))
    big = torch.randn(6, 3) * 1e4  # normalised anyway; a tiny temperature must not overflow
    loss = supervised_nt_xent(big.requires_grad_(), torch.tensor([0, 0, 1, 1, 0, 1]), 1e-3)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(big.grad).all()
    # well-separated, aligned clusters give a lower loss than random directions
    aligned = torch.tensor([[1.0, 0], [1, 0.01], [0, 1], [0.01, 1]])
    mixed = torch.tensor([[1.0, 0], [0, 1], [1, 0.01], [0.01, 1]])
    lab = torch.tensor([0, 0, 1, 1])
    assert supervised_nt_xent(aligned, lab, 0.5) < supervised_nt_xent(mixed, lab, 0.5)


def _blobs(n_demos: int, n_play: int, length: int, dim: int, seed: int):
    """Episodes whose frames are success (mean +1) or failure (mean -1) Gaussian blobs in `dim` dimensions."""
    rng = np.random.default_rng(seed)

    def episode(p_success: float):
        success = rng.random(length) < p_success
        centre = np.where(success[:, None], 1.0, -1.0) * 0.6
        return (centre + rng.normal(size=(length, dim))).astype(np.float32), success

    demos = [episode(0.3) for _ in range(n_demos)]
    play = [episode(0.05) for _ in range(n_play)]
    return [d[0] for d in demos], [d[1] for d in demos], [p[0] for p in play], [p[1] for p in play]


def test_separable_blobs_train_to_high_held_out_f1() -> None:
    torch.manual_seed(0)
    df, ds, pf, ps = _blobs(n_demos=20, n_play=10, length=40, dim=32, seed=0)
    train, val = build_dataset(df, ds, pf, ps, np.random.default_rng(0), val_fraction=0.25, play_negatives=300)
    assert val.positives > 20 and val.negatives > 20
    model = build_classifier(32, TINY)
    seen: list[int] = []
    summary = train_classifier(model, train, TINY, seed=0, device="cpu", on_step=lambda step, terms: seen.append(step))
    assert seen == list(range(1, TINY.steps + 1))
    assert len(summary["history"]["loss"]) == TINY.steps
    assert summary["loss_final"] < summary["loss_first"]
    metrics = classification_metrics(predict_probabilities(model, val.feats), val.labels)
    assert metrics["f1"] > 0.95 and metrics["auroc"] > 0.98, metrics


def test_metrics_on_hand_examples() -> None:
    labels = np.array([0, 0, 1, 1], dtype=bool)
    assert auroc([0.1, 0.2, 0.8, 0.9], labels) == 1.0
    assert auroc([0.9, 0.8, 0.2, 0.1], labels) == 0.0
    assert auroc([0.5, 0.5, 0.5, 0.5], labels) == 0.5
    # one positive (0.4) beats one negative (0.3) of two and ties the other (0.4): (1 + 0.5 + 2) / 4
    assert auroc([0.3, 0.4, 0.4, 0.9], labels) == pytest.approx(3.5 / 4)
    assert math.isnan(auroc([0.1, 0.2], [True, True]))
    m = classification_metrics(torch.tensor([0.9, 0.6, 0.4, 0.2, 0.7]), torch.tensor([1, 1, 1, 0, 0]).bool())
    assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (2, 1, 1, 1)
    assert m["precision"] == pytest.approx(2 / 3) and m["recall"] == pytest.approx(2 / 3)
    assert m["f1"] == pytest.approx(2 / 3) and m["accuracy"] == pytest.approx(3 / 5)
    assert m["auroc"] == pytest.approx(4 / 6) and m["positives"] == 3 and m["negatives"] == 2
    none = classification_metrics([0.1, 0.2], [True, False])
    assert none["precision"] == 0.0 and none["recall"] == 0.0 and none["f1"] == 0.0


def test_auroc_matches_pairwise_definition() -> None:
    rng = np.random.default_rng(0)
    scores = np.round(rng.random(200), 1)  # many ties
    labels = rng.random(200) < 0.3
    pos, neg = scores[labels][:, None], scores[~labels][None, :]
    pairwise = float(((pos > neg) + 0.5 * (pos == neg)).mean())  # P(s+ > s-) + P(s+ = s-) / 2
    assert auroc(scores, labels) == pytest.approx(pairwise, abs=1e-12)
    assert auroc(torch.from_numpy(scores), torch.from_numpy(labels)) == pytest.approx(pairwise, abs=1e-12)


def test_dataset_splits_by_episode_and_labels_play() -> None:
    rng = np.random.default_rng(0)
    demo_feats = [np.full((5 + i, 3), i, np.float32) for i in range(10)]
    demo_success = [np.arange(5 + i) >= 3 for i in range(10)]
    play_feats = [np.full((20, 3), 100 + i, np.float32) for i in range(5)]
    play_success = [np.arange(20) == 7 for _ in range(5)]
    train, val = build_dataset(demo_feats, demo_success, play_feats, play_success, rng, val_fraction=0.2,
                               play_negatives=40)
    for part in (train, val):  # the feature value names the episode
        assert torch.equal(part.feats[:, 0], torch.where(part.from_play, 100 + part.episode, part.episode).float())
    demo_train = set(train.episode[~train.from_play].tolist())
    demo_val = set(val.episode[~val.from_play].tolist())
    play_train = set(train.episode[train.from_play].tolist())
    play_val = set(val.episode[val.from_play].tolist())
    assert len(demo_val) == 2 and not demo_train & demo_val and demo_train | demo_val == set(range(10))
    assert len(play_val) == 1 and not play_train & play_val
    assert sum(len(f) for f in demo_feats) == int((~train.from_play).sum() + (~val.from_play).sum())
    # every play success is kept, play failures are capped at 40
    play = torch.cat([train.labels[train.from_play], val.labels[val.from_play]])
    assert int(play.sum()) == 5 and int((~play).sum()) == 40
    # demo labels are the success flags
    demo_pos = sum(int(s.sum()) for s in demo_success)
    assert int(train.labels[~train.from_play].sum() + val.labels[~val.from_play].sum()) == demo_pos
    assert train.summary()["frames"] == len(train) and train.positives + train.negatives == len(train)
    with pytest.raises(ValueError, match="expected features"):
        build_dataset([np.zeros((4, 3))], [np.zeros(3, bool)], [], [], rng)


def test_no_validation_split_when_asked() -> None:
    df, ds, pf, ps = _blobs(n_demos=3, n_play=2, length=6, dim=4, seed=1)
    train, val = build_dataset(df, ds, pf, ps, np.random.default_rng(0), val_fraction=0.0)
    assert len(val) == 0 and val.feats.shape == (0, 4) and len(train) == 30


@pytest.mark.parametrize("fraction", [0.5, 0.3])
def test_balanced_batches(fraction: float) -> None:
    labels = torch.zeros(1000, dtype=torch.bool)
    labels[:20] = True  # 2% positives
    sampler = BalancedSampler(labels, batch=100, positive_fraction=fraction, generator=torch.Generator().manual_seed(0))
    counts = [int(labels[sampler.sample()].sum()) for _ in range(50)]
    assert all(c == round(fraction * 100) for c in counts)
    # each class is drawn without replacement within a pass: a fresh sampler repeats no negative in its first pass
    fresh = BalancedSampler(labels, batch=100, positive_fraction=fraction, generator=torch.Generator().manual_seed(1))
    negatives = torch.cat([fresh.sample()[fresh.n_pos:] for _ in range(980 // fresh.n_neg)])
    assert len(set(negatives.tolist())) == len(negatives) and not labels[negatives].any()
    with pytest.raises(ValueError, match="both classes"):
        BalancedSampler(torch.zeros(10, dtype=torch.bool), 4, 0.5, torch.Generator())


def test_checkpoint_round_trip(tmp_path) -> None:
    df, ds, pf, ps = _blobs(n_demos=4, n_play=2, length=20, dim=8, seed=2)
    train, _ = build_dataset(df, ds, pf, ps, np.random.default_rng(0))
    cfg = TINY.model_copy(update={"steps": 5})
    model = build_classifier(8, cfg)
    train_classifier(model, train, cfg, seed=0)
    path = tmp_path / "classifier.pt"
    torch.save(classifier_checkpoint(model, cfg, 8, extra={"threshold": 0.5}), path)
    loaded, ckpt = load_classifier(path, "cpu")
    assert ckpt["threshold"] == 0.5 and ckpt["feat_dim"] == 8
    assert torch.equal(loaded.std, model.std) and not torch.equal(model.std, torch.ones(8))
    x = torch.randn(3, 7, 8)  # (T, B, D) as in imagination
    with torch.no_grad():
        p = model.probability(x)
        assert p.shape == (3, 7) and torch.equal(loaded.probability(x), p)
        assert loaded.embed(x).shape == (3, 7, 16)
    from_dict, _ = load_classifier(classifier_checkpoint(model, cfg, 8))
    with torch.no_grad():
        assert torch.equal(from_dict.probability(x), p)


def test_config_rejects_no_loss() -> None:
    with pytest.raises(ValueError, match="both be 0"):
        ClassifierConfig(ce_weight=0.0, contrastive_weight=0.0)


def _moves(n: int, seed: int) -> tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]]:
    """Episodes moving a 1-D position from a random start; success: it moved 0.3 (feats, starts, labels)."""
    g = torch.Generator().manual_seed(seed)
    feats, starts, labels = [], [], []
    for _ in range(n):
        start, speed = torch.rand(1, generator=g), 0.02 * torch.rand(1, generator=g)
        pos = start + speed * torch.arange(40.0)  # (T,)
        f = torch.stack([pos, 0.1 * torch.randn(40, generator=g)], 1)  # (T, 2)
        feats.append(f)
        starts.append(f[:1].expand_as(f))
        labels.append(pos - start >= 0.3)
    return feats, starts, labels


def test_start_conditioned_classifier_learns_success_relative_to_the_start() -> None:
    feats, starts, labels = _moves(60, seed=0)
    scores = {}
    for conditioned in (False, True):
        cfg = TINY.model_copy(update={"condition_on_start": conditioned, "steps": 300})
        model = build_classifier(2, cfg)
        inputs = [model.inputs(f, s) for f, s in zip(feats, starts)]
        assert inputs[0].shape == (40, 4 if conditioned else 2)
        train, val = build_dataset(inputs[:40], labels[:40], inputs[40:], labels[40:], np.random.default_rng(0),
                                   val_fraction=0.25)
        torch.manual_seed(0)
        train_classifier(model, train, cfg, seed=0)
        scores[conditioned] = classification_metrics(predict_probabilities(model, val.feats), val.labels)["auroc"]
        probe = model.probability(torch.tensor([[0.7, 0.0]]), torch.tensor([[0.2, 0.0]]) if conditioned else None)
        if conditioned:
            assert probe.shape == (1,) and probe.item() > 0.5  # moved 0.5 from its start
            with pytest.raises(ValueError, match="start"):
                model.probability(torch.tensor([[0.7, 0.0]]))
    # the position alone cannot say how far it moved; with the start beside it the rule is a line
    assert scores[True] > 0.97 and scores[True] > scores[False] + 0.1, scores



TINY_WM = WorldModelConfig(deter=16, stoch=4, classes=4, hidden=16)


def _world_model(obs_shapes: dict[str, tuple[int, ...]] | None = None):
    """A tiny untrained world model that decodes proprio (3) and a scene (6); seeded."""
    torch.manual_seed(0)
    return build_world_model(obs_shapes or {"proprio": (3,), "scene": (6,)}, 7, TINY_WM).eval()


def test_decoded_scene_oracle_judges_the_decoded_scene_against_the_decoded_start() -> None:
    model = _world_model()
    feats, starts = torch.randn(5, model.rssm.feat_dim), torch.randn(5, model.rssm.feat_dim)
    oracle = DecodedSceneOracle(model, lambda start, now: now[1] > start[1])  # "the slider moved right"
    with torch.no_grad():
        moved = model.decode(feats)["scene"][:, 1] > model.decode(starts)["scene"][:, 1]
    assert torch.equal(oracle.probability(feats, starts), moved.float())
    assert 0 < int(moved.sum()) < 5  # both verdicts occur
    with pytest.raises(ValueError, match="scene"):
        DecodedSceneOracle(_world_model({"proprio": (3,)}), lambda start, now: True)


def test_a_decoded_scene_classifier_reads_the_world_models_decoded_scene() -> None:
    model = _world_model()
    cfg = TINY.model_copy(update={"decoded_keys": ["scene"], "condition_on_start": True})
    classifier = build_classifier(6, cfg)
    feats, starts = torch.randn(5, model.rssm.feat_dim), torch.randn(5, model.rssm.feat_dim)
    with torch.no_grad():
        seen = classifier.view(model, feats)
        assert torch.equal(seen, model.decode(feats)["scene"])  # (5, 6), the decoded scene, not the latent
        expected = classifier.probability(seen, model.decode(starts)["scene"])
    torch.testing.assert_close(classifier_reward(classifier, model)(feats, starts), expected)
    plain = build_classifier(model.rssm.feat_dim, TINY)
    assert torch.equal(plain.view(model, feats), feats)
