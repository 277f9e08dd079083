"""Datasets, class-balanced training, metrics and checkpoints of the latent success classifier."""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from diwa.config import ClassifierConfig
from diwa.guards import check_finite_checkpoint, check_finite_loss, check_finite_params, read_checkpoint, rebuilding
from diwa.reward.classifier import SuccessClassifier, build_classifier, classifier_loss

ArrayLike = np.ndarray | torch.Tensor


@dataclass
class LabelledFeatures:
    """Frames of world-model features with success labels and where each frame came from."""

    feats: torch.Tensor  # (N, in_dim) float32, the classifier's inputs (features, and start features if conditioned)
    labels: torch.Tensor  # (N,) bool, True: success
    episode: torch.Tensor  # (N,) int64, index of the episode within its source
    from_play: torch.Tensor  # (N,) bool, True: a play frame, False: a demo frame
    imagined: torch.Tensor | None = None  # (N,) bool, True: an open-loop imagined frame; None: none are

    def __post_init__(self) -> None:
        if self.imagined is None:
            self.imagined = torch.zeros(len(self.labels), dtype=torch.bool)

    def __len__(self) -> int:
        return len(self.labels)

    @property
    def positives(self) -> int:
        """Number of success frames."""
        return int(self.labels.sum())

    @property
    def negatives(self) -> int:
        """Number of failure frames."""
        return len(self) - self.positives

    def summary(self) -> dict[str, int]:
        """Frame counts by label and source."""
        play = self.from_play
        return {"frames": len(self), "positives": self.positives, "negatives": self.negatives,
                "demo_frames": int((~play).sum()), "play_frames": int(play.sum()),
                "play_positives": int((play & self.labels).sum()), "imagined_frames": int(self.imagined.sum()),
                "imagined_positives": int((self.imagined & self.labels).sum())}

    def with_imagined(self, feats: Sequence[ArrayLike], labels: Sequence[ArrayLike], episodes: Sequence[int],
                      from_play: bool) -> LabelledFeatures:
        """These frames plus imagined windows (each (L, D) with labels (L,)) from episodes of one source."""
        f, y, _, _ = _flatten(feats, labels, "imagined", self.feats.shape[1])
        ep = torch.cat([torch.full((len(x),), int(e), dtype=torch.int64) for x, e in zip(feats, episodes)]) \
            if len(feats) else torch.zeros(0, dtype=torch.int64)
        n = len(y)
        return LabelledFeatures(torch.cat([self.feats, f]), torch.cat([self.labels, y]), torch.cat([self.episode, ep]),
                                torch.cat([self.from_play, torch.full((n,), from_play, dtype=torch.bool)]),
                                torch.cat([self.imagined, torch.ones(n, dtype=torch.bool)]))


def _as_feats(x: ArrayLike) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x).detach().cpu().float()


def _as_labels(x: ArrayLike) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x).detach().cpu().bool()


def _flatten(feats: Sequence[ArrayLike], success: Sequence[ArrayLike], what: str,
             dim: int | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int | None]:
    """Concatenated features (N, D), labels (N,) and episode ids (N,) of one source."""
    if len(feats) != len(success):
        raise ValueError(f"{what}: {len(feats)} feature arrays but {len(success)} success arrays")
    fs, ls, es = [], [], []
    for i, (f, s) in enumerate(zip(feats, success)):
        f, s = _as_feats(f), _as_labels(s)
        if f.ndim != 2 or s.shape != f.shape[:1]:
            raise ValueError(f"{what} episode {i}: expected features (T, D) and success (T,), got "
                             f"{tuple(f.shape)} and {tuple(s.shape)}")
        if dim is not None and f.shape[1] != dim:
            raise ValueError(f"{what} episode {i}: feature size {f.shape[1]}, expected {dim}")
        dim = f.shape[1]
        fs.append(f)
        ls.append(s)
        es.append(torch.full((len(f),), i, dtype=torch.int64))
    if not fs:
        return torch.zeros(0, dim or 0), torch.zeros(0, dtype=torch.bool), torch.zeros(0, dtype=torch.int64), dim
    return torch.cat(fs), torch.cat(ls), torch.cat(es), dim


def _split_episodes(n: int, val_fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Boolean mask (n,) of held-out episodes: round(val_fraction * n), at least 1 and at most n - 1 when n >= 2."""
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    else:
        n_val = 0
    held = np.zeros(n, dtype=bool)
    held[rng.permutation(n)[:n_val]] = True
    return held


def build_dataset(demo_feats: Sequence[ArrayLike], demo_success: Sequence[ArrayLike], play_feats: Sequence[ArrayLike],
                  play_success: Sequence[ArrayLike], rng: np.random.Generator, val_fraction: float = 0.2,
                  play_negatives: int | None = None) -> tuple[LabelledFeatures, LabelledFeatures]:
    """Train and held-out frames, split by episode: demo and play episodes each lose `val_fraction` to val.

    Labels are the per-frame success flags: demo frames after success and play frames whose
    scene already shows the skill done are positives, every other frame is a negative. At
    most `play_negatives` failure frames of play (drawn uniformly over all play frames, before
    the split; None: all) are kept; play successes are always kept, they are rare and hard.
    """
    d_feats, d_labels, d_ep, dim = _flatten(demo_feats, demo_success, "demos", None)
    p_feats, p_labels, p_ep, dim = _flatten(play_feats, play_success, "play", dim)
    if dim is None:
        raise ValueError("no demo or play episodes given")
    if len(d_feats) == 0:
        d_feats = d_feats.reshape(0, dim)
    if len(p_feats) == 0:
        p_feats = p_feats.reshape(0, dim)

    keep = torch.ones(len(p_labels), dtype=torch.bool)
    neg_idx = torch.nonzero(~p_labels).squeeze(1).numpy()
    if play_negatives is not None and len(neg_idx) > play_negatives:
        drop = rng.choice(neg_idx, size=len(neg_idx) - play_negatives, replace=False)
        keep[torch.from_numpy(drop)] = False
    p_feats, p_labels, p_ep = p_feats[keep], p_labels[keep], p_ep[keep]

    demo_val = torch.from_numpy(_split_episodes(len(demo_feats), val_fraction, rng))
    play_val = torch.from_numpy(_split_episodes(len(play_feats), val_fraction, rng))
    feats = torch.cat([d_feats, p_feats])
    labels = torch.cat([d_labels, p_labels])
    episode = torch.cat([d_ep, p_ep])
    from_play = torch.cat([torch.zeros(len(d_labels), dtype=torch.bool), torch.ones(len(p_labels), dtype=torch.bool)])
    held = torch.cat([demo_val[d_ep], play_val[p_ep]])

    def part(mask: torch.Tensor) -> LabelledFeatures:
        return LabelledFeatures(feats[mask], labels[mask], episode[mask], from_play[mask])

    return part(~held), part(held)


class BalancedSampler:
    """Batches of indices with a fixed number of positives, each class drawn without replacement per pass."""

    def __init__(self, labels: torch.Tensor, batch: int, positive_fraction: float, generator: torch.Generator) -> None:
        labels = labels.detach().cpu().bool()
        self.pos = torch.nonzero(labels).squeeze(1)  # (P,)
        self.neg = torch.nonzero(~labels).squeeze(1)  # (N,)
        if len(self.pos) == 0 or len(self.neg) == 0:
            raise ValueError(f"class-balanced batches need both classes, got {len(self.pos)} positives and "
                             f"{len(self.neg)} negatives")
        if batch < 2:
            raise ValueError(f"batch must be >= 2, got {batch}")
        self.n_pos = min(max(int(round(positive_fraction * batch)), 1), batch - 1)
        self.n_neg = batch - self.n_pos
        self.generator = generator
        self._queues: dict[str, torch.Tensor] = {"pos": self.pos[:0], "neg": self.neg[:0]}

    def _take(self, key: str, pool: torch.Tensor, n: int) -> torch.Tensor:
        out = []
        while n > 0:
            if len(self._queues[key]) == 0:
                self._queues[key] = pool[torch.randperm(len(pool), generator=self.generator)]
            got = self._queues[key][:n]
            self._queues[key] = self._queues[key][len(got):]
            out.append(got)
            n -= len(got)
        return torch.cat(out)

    def sample(self) -> torch.Tensor:
        """Indices (B,) of one batch: n_pos positives, then n_neg negatives."""
        return torch.cat([self._take("pos", self.pos, self.n_pos), self._take("neg", self.neg, self.n_neg)])


def train_classifier(model: SuccessClassifier, train: LabelledFeatures, cfg: ClassifierConfig, *, seed: int,
                     device: torch.device | str = "cpu",
                     on_step: Callable[[int, dict[str, float]], None] | None = None) -> dict[str, Any]:
    """Fit the normaliser on `train`, then AdamW on class-balanced batches; returns a summary of the losses.

    `on_step(step, terms)` (1-based step; loss, ce, contrastive, accuracy as floats) is called
    after every step. The summary holds the means of each term over the first and the last
    10% of steps, the per-step history and the wall time. A NaN/Inf loss or final weight is a NonFiniteError.
    """
    device = torch.device(device)
    model.to(device)
    model.fit_normalizer(train.feats)
    feats, labels = train.feats.to(device), train.labels.to(device)
    generator = torch.Generator().manual_seed(seed)
    sampler = BalancedSampler(train.labels, cfg.batch, cfg.positive_fraction, generator)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    history: list[torch.Tensor] = []
    names = ("loss", "ce", "contrastive", "accuracy")
    start = time.perf_counter()
    model.train()
    for step in range(1, cfg.steps + 1):
        idx = sampler.sample().to(device)
        loss, terms = classifier_loss(model, feats[idx], labels[idx], temperature=cfg.temperature,
                                      ce_weight=cfg.ce_weight, contrastive_weight=cfg.contrastive_weight)
        check_finite_loss("classifier", step, {k: terms[k] for k in ("ce", "contrastive", "loss")},
                          "lower classifier.lr?")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        row = torch.stack([terms[k] for k in names])
        history.append(row)
        if on_step is not None:
            on_step(step, dict(zip(names, row.tolist())))
    check_finite_params("classifier", model, "lower classifier.lr?")
    model.eval()
    table = torch.stack(history).cpu()  # (steps, 4)
    k = max(1, cfg.steps // 10)
    summary: dict[str, Any] = {"steps": cfg.steps, "seconds": time.perf_counter() - start,
                               "batch_positives": sampler.n_pos, "batch_negatives": sampler.n_neg}
    for j, name in enumerate(names):
        summary[f"{name}_first"] = float(table[:k, j].mean())
        summary[f"{name}_final"] = float(table[-k:, j].mean())
    summary["history"] = {name: table[:, j].tolist() for j, name in enumerate(names)}
    return summary


@torch.no_grad()
def predict_probabilities(model: SuccessClassifier, feats: torch.Tensor, batch: int = 8192) -> torch.Tensor:
    """P(success) (N,) on the CPU for classifier inputs (N, in_dim), scored in chunks on the model's device."""
    model.eval()
    device = model.mean.device
    out = [torch.sigmoid(model(feats[i:i + batch].to(device))).cpu() for i in range(0, len(feats), batch)]
    return torch.cat(out) if out else torch.zeros(0)


def auroc(scores: ArrayLike, labels: ArrayLike) -> float:
    """Area under the ROC curve by the rank statistic (Mann-Whitney U, ties count half); NaN with one class only."""
    s = np.asarray(scores.detach().cpu() if isinstance(scores, torch.Tensor) else scores, dtype=np.float64).ravel()
    y = np.asarray(labels.detach().cpu() if isinstance(labels, torch.Tensor) else labels).astype(bool).ravel()
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    _, inverse, counts = np.unique(s, return_inverse=True, return_counts=True)
    first = np.cumsum(counts) - counts  # 0-based rank of each distinct value's first occurrence
    ranks = first[inverse] + (counts[inverse] + 1) / 2.0  # 1-based average ranks (N,)
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def classification_metrics(probs: ArrayLike, labels: ArrayLike, threshold: float = 0.5) -> dict[str, float]:
    """Precision, recall, F1, AUROC and accuracy at `threshold`, with the confusion counts.

    Precision (recall) is 0 when nothing is predicted (labelled) positive; AUROC is NaN with one class.
    """
    p = np.asarray(probs.detach().cpu() if isinstance(probs, torch.Tensor) else probs, dtype=np.float64).ravel()
    y = np.asarray(labels.detach().cpu() if isinstance(labels, torch.Tensor) else labels).astype(bool).ravel()
    if p.shape != y.shape:
        raise ValueError(f"probs and labels differ in size: {p.shape} vs {y.shape}")
    pred = p >= threshold
    tp, fp = int((pred & y).sum()), int((pred & ~y).sum())
    fn, tn = int((~pred & y).sum()), int((~pred & ~y).sum())
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    n = len(y)
    return {"precision": precision, "recall": recall, "f1": f1, "auroc": auroc(p, y),
            "accuracy": (tp + tn) / n if n else float("nan"), "tp": tp, "fp": fp, "tn": tn, "fn": fn,
            "n": n, "positives": tp + fn, "negatives": tn + fp}


def classifier_checkpoint(model: SuccessClassifier, cfg: ClassifierConfig, feat_dim: int,
                          extra: Mapping[str, Any] = ()) -> dict[str, Any]:
    """What a classifier file holds: weights (normaliser included), the config and the feature size."""
    if feat_dim != model.feat_dim:
        raise ValueError(f"feat_dim {feat_dim} does not match the model's {model.feat_dim}")
    return {"state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "config": cfg.model_dump(mode="json"), "feat_dim": int(feat_dim), **dict(extra)}


def load_classifier(path_or_dict: str | Path | Mapping[str, Any], device: torch.device | str = "cpu",
                    made_by: str | None = None) -> tuple[SuccessClassifier, dict[str, Any]]:
    """Rebuild a SuccessClassifier (in eval mode) from `classifier_checkpoint` output or a file of it (weights_only);
    a damaged or non-finite one is a CheckpointError naming it and `made_by`, the stage that writes it."""
    if isinstance(path_or_dict, Mapping):
        ckpt, where = dict(path_or_dict), "classifier checkpoint"
    else:
        ckpt, where = read_checkpoint(path_or_dict, made_by=made_by, map_location=device), str(path_or_dict)
    with rebuilding(where, "classifier", made_by):
        cfg = ClassifierConfig.model_validate(ckpt["config"])
        model = build_classifier(int(ckpt["feat_dim"]), cfg)
        model.load_state_dict(ckpt["state_dict"])
    check_finite_checkpoint(where, model, made_by)
    return model.to(device).eval(), ckpt
