"""The latent success classifier (the reward in imagination) and its supervised contrastive loss."""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from diwa.config import ClassifierConfig

STD_FLOOR_RATIO = 0.1  # no feature is scaled up more than 10x relative to the average feature spread
STD_FLOOR_ABS = 1e-3  # and never by more than 1000x (constant features in the training set)


def relu_mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    """Linear-ReLU blocks of the given hidden widths, then a linear output layer."""
    blocks: list[nn.Module] = []
    dim = in_dim
    for width in hidden:
        blocks += [nn.Linear(dim, width), nn.ReLU()]
        dim = width
    blocks.append(nn.Linear(dim, out_dim))
    return nn.Sequential(*blocks)


class SuccessClassifier(nn.Module):
    """P(success | world-model feature): normaliser, embedding MLP, then a classification MLP to one logit.

    Every method takes features of shape (..., D) and keeps the leading dimensions, so the
    same network scores a batch (B, D) or imagined rollouts (T, B, D).
    """

    def __init__(self, feat_dim: int, embed: Sequence[int] = (256, 256), embed_dim: int = 128,
                 head: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        self.feat_dim, self.embed_dim = feat_dim, embed_dim
        self.register_buffer("mean", torch.zeros(feat_dim))
        self.register_buffer("std", torch.ones(feat_dim))
        self.embedder = relu_mlp(feat_dim, embed, embed_dim)
        self.head = relu_mlp(embed_dim, head, 1)

    @torch.no_grad()
    def fit_normalizer(self, feats: torch.Tensor) -> None:
        """Set the normaliser's mean and std from training features (N, D)."""
        feats = feats.to(self.mean.device, torch.float32)
        std = feats.std(0, correction=0)  # (D,)
        floor = max(STD_FLOOR_ABS, STD_FLOOR_RATIO * float(std.mean()))
        self.mean.copy_(feats.mean(0))
        self.std.copy_(std.clamp_min(floor))

    def normalize(self, feats: torch.Tensor) -> torch.Tensor:
        """Standardised features (..., D)."""
        return (feats - self.mean) / self.std

    def embed(self, feats: torch.Tensor) -> torch.Tensor:
        """Embedding (..., E), not L2-normalised."""
        return self.embedder(self.normalize(feats))

    def embed_and_logits(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Embedding (..., E) and success logit (...) in one pass."""
        emb = self.embed(feats)
        return emb, self.head(emb).squeeze(-1)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        """Success logits (...) of features (..., D)."""
        return self.embed_and_logits(feats)[1]

    def probability(self, feats: torch.Tensor) -> torch.Tensor:
        """P(success) (...) of features (..., D)."""
        return torch.sigmoid(self(feats))


def build_classifier(feat_dim: int, cfg: ClassifierConfig) -> SuccessClassifier:
    """A SuccessClassifier sized by `cfg`."""
    return SuccessClassifier(feat_dim, embed=cfg.embed, embed_dim=cfg.embed_dim, head=cfg.head)


def supervised_nt_xent(embeddings: torch.Tensor, labels: torch.Tensor, temperature: float) -> torch.Tensor:
    """Supervised NT-Xent (SupCon, the mean over positives outside the log); our own implementation.

    Embeddings (B, E) are L2-normalised here. For anchor i, with P(i) the other samples of
    its label and A(i) all other samples:
        l_i = -1/|P(i)| sum_{p in P(i)} log( exp(s_ip / t) / sum_{a in A(i)} exp(s_ia / t) ),
    s the cosine similarity. The loss is the mean of l_i over anchors that have a positive;
    it is 0 (still attached to the graph) when none has. The log-softmax runs through
    logsumexp over rows that always hold a finite entry, so it neither overflows nor gives NaN.
    """
    if embeddings.ndim != 2 or labels.shape != embeddings.shape[:1]:
        raise ValueError(f"expected embeddings (B, E) and labels (B,), got {tuple(embeddings.shape)} "
                         f"and {tuple(labels.shape)}")
    z = F.normalize(embeddings, dim=-1)  # (B, E)
    same = labels[:, None] == labels[None, :]  # (B, B)
    eye = torch.eye(len(z), dtype=torch.bool, device=z.device)
    pos = same & ~eye  # (B, B)
    valid = pos.any(1)  # (B,) anchors with at least one positive
    if not bool(valid.any()):
        return embeddings.sum() * 0.0
    logits = (z[valid] @ z.T) / temperature  # (V, B)
    logits = logits.masked_fill(eye[valid], float("-inf"))  # an anchor is not its own candidate
    log_prob = logits - torch.logsumexp(logits, dim=1, keepdim=True)  # (V, B)
    pos_v = pos[valid]  # (V, B)
    mean_pos = log_prob.masked_fill(~pos_v, 0.0).sum(1) / pos_v.sum(1)  # (V,)
    return -mean_pos.mean()


def classifier_loss(model: SuccessClassifier, feats: torch.Tensor, labels: torch.Tensor, *, temperature: float,
                    ce_weight: float, contrastive_weight: float) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """contrastive_weight * supervised NT-Xent + ce_weight * BCE on a batch (B, D), (B,) bool; and its terms."""
    emb, logits = model.embed_and_logits(feats)  # (B, E), (B,)
    target = labels.float()
    ce = F.binary_cross_entropy_with_logits(logits, target)
    contrastive = supervised_nt_xent(emb, labels, temperature)
    loss = contrastive_weight * contrastive + ce_weight * ce
    accuracy = ((logits > 0) == labels).float().mean()
    terms = {"loss": loss.detach(), "ce": ce.detach(), "contrastive": contrastive.detach(),
             "accuracy": accuracy.detach()}
    return loss, terms
