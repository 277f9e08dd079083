"""The latent success classifier (the reward in imagination) and its supervised contrastive loss."""
from __future__ import annotations

from typing import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from diwa.config import ClassifierConfig
from diwa.nn import mlp
from diwa.world_model.rssm import WorldModel

STD_FLOOR_RATIO = 0.1  # no feature is scaled up more than 10x relative to the average feature spread
STD_FLOOR_ABS = 1e-3  # and never by more than 1000x (constant features in the training set)


def decoded_view(world_model: WorldModel, feats: torch.Tensor, keys: Sequence[str] | None) -> torch.Tensor:
    """World-model features (..., D) as a classifier reads them: themselves (keys None), or the decoded keys (..., S)."""
    if not keys:
        return feats
    decoded = world_model.decode(feats)
    return torch.cat([decoded[k] for k in keys], -1)


class SuccessClassifier(nn.Module):
    """P(success | world-model feature[, the episode's start feature]): normaliser, embedding MLP, classification MLP.

    A skill's oracle judges the scene against the scene its episode started from ("the slider moved
    10 cm"), which the current frame alone does not show. With `start_conditioned` the network reads
    the current feature and the episode's first feature side by side, input (..., 2D); without, (..., D).
    `inputs(feats, starts)` builds that input; `forward`, `embed` and the normaliser take it. With
    `decoded_keys` the "features" are the world model's decoded predictions of those observation keys
    (`view`), so the classifier cannot key on what the scene does not show. Leading
    dimensions are kept, so the same network scores a batch (B, D) or imagined rollouts (T, B, D).
    """

    def __init__(self, feat_dim: int, embed: Sequence[int] = (256, 256), embed_dim: int = 128,
                 head: Sequence[int] = (256, 256), start_conditioned: bool = False,
                 decoded_keys: Sequence[str] | None = None) -> None:
        super().__init__()
        self.feat_dim, self.embed_dim, self.start_conditioned = feat_dim, embed_dim, start_conditioned
        self.decoded_keys = tuple(decoded_keys) if decoded_keys else None  # see `view`
        self.in_dim = feat_dim * (2 if start_conditioned else 1)
        self.register_buffer("mean", torch.zeros(self.in_dim))
        self.register_buffer("std", torch.ones(self.in_dim))
        self.embedder = mlp(self.in_dim, embed, embed_dim, act=nn.ReLU)
        self.head = mlp(embed_dim, head, 1, act=nn.ReLU)

    def view(self, world_model: WorldModel, feats: torch.Tensor) -> torch.Tensor:
        """What this classifier reads of world-model features (..., D): them, or their decoded keys (..., S)."""
        return decoded_view(world_model, feats, self.decoded_keys)

    def inputs(self, feats: torch.Tensor, starts: torch.Tensor | None = None) -> torch.Tensor:
        """The network's input (..., in_dim) for features (..., D) of episodes that started at `starts` (..., D)."""
        if not self.start_conditioned:
            return feats
        if starts is None:
            raise ValueError("this classifier is start-conditioned: pass the episode's start features")
        return torch.cat([feats, starts.expand_as(feats)], -1)

    @torch.no_grad()
    def fit_normalizer(self, inputs: torch.Tensor) -> None:
        """Set the normaliser's mean and std from training inputs (N, in_dim)."""
        inputs = inputs.to(self.mean.device, torch.float32)
        std = inputs.std(0, correction=0)  # (in_dim,)
        floor = max(STD_FLOOR_ABS, STD_FLOOR_RATIO * float(std.mean()))
        self.mean.copy_(inputs.mean(0))
        self.std.copy_(std.clamp_min(floor))

    def normalize(self, inputs: torch.Tensor) -> torch.Tensor:
        """Standardised inputs (..., in_dim)."""
        return (inputs - self.mean) / self.std

    def embed(self, inputs: torch.Tensor) -> torch.Tensor:
        """Embedding (..., E), not L2-normalised."""
        return self.embedder(self.normalize(inputs))

    def embed_and_logits(self, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Embedding (..., E) and success logit (...) in one pass."""
        emb = self.embed(inputs)
        return emb, self.head(emb).squeeze(-1)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        """Success logits (...) of inputs (..., in_dim)."""
        return self.embed_and_logits(inputs)[1]

    def probability(self, feats: torch.Tensor, starts: torch.Tensor | None = None) -> torch.Tensor:
        """P(success) (...) of features (..., D) (and their episodes' start features (..., D) if start-conditioned)."""
        return torch.sigmoid(self(self.inputs(feats, starts)))


def build_classifier(feat_dim: int, cfg: ClassifierConfig) -> SuccessClassifier:
    """A SuccessClassifier sized by `cfg`."""
    return SuccessClassifier(feat_dim, embed=cfg.embed, embed_dim=cfg.embed_dim, head=cfg.head,
                             start_conditioned=cfg.condition_on_start, decoded_keys=cfg.decoded_keys)


def classifier_reward(classifier: SuccessClassifier, world_model: WorldModel) -> Callable[[torch.Tensor, torch.Tensor],
                                                                                        torch.Tensor]:
    """The reward on world-model features (B, D) of episodes started at (B, D): the classifier's P(success) (B,)."""
    def reward(feats: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return classifier.probability(classifier.view(world_model, feats), classifier.view(world_model, starts))

    return reward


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
