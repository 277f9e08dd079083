"""The fidelity gate's measures on hand-made cases where imagination is known right and known wrong."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from diwa.evaluation.fidelity import chunk_fidelity, ordering, prior_chunk_fidelity
from diwa.evaluation.gate import pooled
from diwa.world_model.dynamics import chunk_windows

CHUNK = 2


class Integrator(nn.Module):
    """The toy world exactly: state (x, y, z, light) moves by each action; `offset` (m) and `toggle` make it wrong."""

    chunk = CHUNK

    def __init__(self, offset: float = 0.0, toggle: bool = False) -> None:
        super().__init__()
        self.unused = nn.Parameter(torch.zeros(1))  # where chunk_fidelity looks up the device
        self.offset, self.toggle = offset, toggle

    def forward(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        frames = state[:, None] + torch.cumsum(actions, 1)  # (B, Ta, 4)
        frames[..., 0] += self.offset
        if self.toggle:
            frames[..., 3] = 1 - state[:, None, 3]
        return frames


def _episodes() -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Two episodes of 6 actions; the light (dim 3) switches on in episode 0's second chunk only."""
    rng = np.random.default_rng(0)
    states, actions = [], []
    for ep in range(2):
        a = rng.uniform(-0.01, 0.01, (6, 4)).astype(np.float32)
        a[:, 3] = 0
        if ep == 0:
            a[3, 3] = 1.0
        s = np.concatenate([np.zeros((1, 4), np.float32), np.cumsum(a, 0)])  # (7, 4)
        states.append(s)
        actions.append(a)
    return states, actions


def _score(model: nn.Module) -> dict:
    states, actions = _episodes()
    return chunk_fidelity(model, states, actions, position=slice(0, 3), scene=slice(3, 4),
                          event_size=np.array([0.5]), names=["light"])


def test_windows_are_the_executed_chunks() -> None:
    states, actions = _episodes()
    first, acts, frames = chunk_windows(states, actions, CHUNK, stride=CHUNK)  # what chunk_fidelity scores
    end = frames[:, -1]
    assert first.shape == (6, 4) and acts.shape == (6, CHUNK, 4)  # 3 chunks per episode
    np.testing.assert_array_equal(first[1], states[0][2])
    np.testing.assert_array_equal(end[1], states[0][4])
    with pytest.raises(ValueError, match="whole chunk"):
        chunk_fidelity(Integrator(), [states[0][:2]], [actions[0][:1]], position=slice(0, 3), scene=slice(3, 4),
                       event_size=np.array([0.5]), names=["light"])


def test_a_faithful_model_scores_perfectly() -> None:
    score = _score(Integrator())
    assert score["chunks"] == 6 and score["contact_chunks"] == 1
    assert score["ee_error_free_cm"] == pytest.approx(0.0, abs=1e-5)
    assert score["ee_error_contact_cm"] == pytest.approx(0.0, abs=1e-5)
    assert score["event_recall"] == 1.0 and score["event_precision"] == 1.0
    assert score["false_events_per_100_chunks"] == 0.0
    assert score["events"]["light"] == {"real": 1, "imagined": 1, "both": 1}


def test_a_model_that_is_off_and_invents_toggles_is_caught() -> None:
    score = _score(Integrator(offset=0.01, toggle=True))
    assert score["ee_error_free_cm"] == pytest.approx(1.0, abs=1e-4)  # 1 cm off in x
    assert score["events"]["light"] == {"real": 1, "imagined": 6, "both": 1}  # a toggle in every chunk
    assert score["event_precision"] == pytest.approx(1 / 6)
    assert score["false_events_per_100_chunks"] == pytest.approx(100 * 5 / 6)


class PriorIntegrator(nn.Module):
    """A world model whose features are the toy's xyz: its prior integrates the actions, its decoder reads proprio
    (xyz, then `offset` m in x) and, with `decodes_scene`, a light that is always off."""

    def __init__(self, offset: float = 0.0, decodes_scene: bool = False) -> None:
        super().__init__()
        self.unused = nn.Parameter(torch.zeros(1))
        self.offset, self.decodes_scene = offset, decodes_scene
        self.vector_keys = ["proprio", "scene"] if decodes_scene else ["proprio"]
        self.rssm = self

    def split_features(self, feat: torch.Tensor) -> "_Xyz":
        return _Xyz(feat)

    def imagine(self, state: "_Xyz", actions: torch.Tensor, sample: bool) -> "_Xyz":
        return _Xyz(state.xyz[:, None] + torch.cumsum(actions[..., :3], 1))  # (B, H, 3) every step's xyz

    def decode(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        out = {"proprio": feat + torch.tensor([self.offset, 0.0, 0.0])}
        if self.decodes_scene:
            out["scene"] = torch.zeros(len(feat), 1)
        return out


class _Xyz:
    """The toy prior's latent state: the end effector's xyz (B, 3), or (B, H, 3) over an imagined horizon."""

    def __init__(self, xyz: torch.Tensor) -> None:
        self.xyz = xyz

    def features(self) -> torch.Tensor:
        return self.xyz


def _prior_score(model: nn.Module) -> dict:
    states, actions = _episodes()
    observations = [{"proprio": s[:, :3], "scene": s[:, 3:]} for s in states]
    features = [s[:, :3] for s in states]  # the posterior of each real frame: its xyz
    return prior_chunk_fidelity(model, features, observations, actions, chunk=CHUNK, position_key="proprio",
                                scene_key="scene", event_size=np.array([0.5]), names=["light"])


def test_the_prior_variant_scores_the_decoded_end_effector() -> None:
    right = _prior_score(PriorIntegrator())
    assert right["chunks"] == 6 and right["contact_chunks"] == 1  # contact from the real scene
    assert right["ee_error_free_cm"] == pytest.approx(0.0, abs=1e-5)
    assert right["ee_error_contact_cm"] == pytest.approx(0.0, abs=1e-5)
    assert right["false_events_per_100_chunks"] is None and right["events"]["light"]["imagined"] is None  # no scene
    off = _prior_score(PriorIntegrator(offset=0.02, decodes_scene=True))
    assert off["ee_error_free_cm"] == pytest.approx(2.0, abs=1e-4)
    # the decoded light stays off: the real switch-on is missed, and the chunk after it imagines it off again
    assert off["events"]["light"] == {"real": 1, "imagined": 1, "both": 0} and off["event_recall"] == 0.0
    with pytest.raises(ValueError, match="decodes"):
        prior_chunk_fidelity(PriorIntegrator(), [], [], [], chunk=CHUNK, position_key="blocks", scene_key="scene",
                             event_size=np.array([0.5]), names=["light"])


def test_ordering_counts_pairs_and_ties_as_disagreement() -> None:
    real = {"base": 0.8, "noise0.1": 0.7, "noise0.3": 0.4}
    assert ordering(real, {"base": 0.9, "noise0.1": 0.8, "noise0.3": 0.5}) == {
        "pairs": 3, "pairs_agree": 3, "imagined_pick": "base", "pick_is_real_best": True}
    flat = ordering(real, {"base": 0.9, "noise0.1": 0.9, "noise0.3": 0.95})  # imagination cannot tell
    assert flat["pairs_agree"] == 0 and flat["imagined_pick"] == "noise0.3" and not flat["pick_is_real_best"]
    with pytest.raises(ValueError):
        ordering({"base": 1.0}, {"base": 1.0})


def test_pooled_means_rates_and_sums_pairs() -> None:
    def run(fail: float | None, agree: int) -> dict:
        return {"replay": {"given_real_failure": fail, "given_real_success": 1.0}, "real": {"success_rate": 0.5},
                "ordering": {"pairs": 3, "pairs_agree": agree, "pick_is_real_best": agree == 3}}

    gate = pooled({"a": run(0.2, 3), "b": run(0.6, 1), "c": run(None, 2)})
    assert gate["replay_given_real_failure"] == pytest.approx(0.4)  # None (no real failure) left out
    assert gate["pairs"] == 9 and gate["pairs_agree"] == 6 and gate["picks_real_best"] == 1 and gate["skills"] == 3
    assert gate["ee_error_free_cm"] is None

