"""The one MLP builder: layout, state_dict keys and initialisation equal to the hand-built Sequential."""
from __future__ import annotations

import torch
from torch import nn

from diwa.nn import mlp


def _hand_built(in_dim: int, widths: list[int], out_dim: int, act: type[nn.Module], norm: bool) -> nn.Sequential:
    blocks: list[nn.Module] = []
    dim = in_dim
    for width in widths:
        blocks += [nn.Linear(dim, width), *([nn.LayerNorm(width)] if norm else []), act()]
        dim = width
    return nn.Sequential(*blocks, nn.Linear(dim, out_dim))


def test_layout_per_block() -> None:
    net = mlp(6, [8, 4], 3, act=nn.Mish, norm=True)
    assert [type(m) for m in net] == [nn.Linear, nn.LayerNorm, nn.Mish, nn.Linear, nn.LayerNorm, nn.Mish, nn.Linear]
    assert [(m.in_features, m.out_features) for m in net if isinstance(m, nn.Linear)] == [(6, 8), (8, 4), (4, 3)]
    assert [type(m) for m in mlp(6, [8], 3)] == [nn.Linear, nn.SiLU, nn.Linear]  # defaults: SiLU, no norm


def test_no_hidden_widths_is_one_linear() -> None:
    net = mlp(5, [], 2, act=nn.ReLU)
    assert len(net) == 1 and isinstance(net[0], nn.Linear)
    assert list(net.state_dict()) == ["0.weight", "0.bias"]


def test_state_dict_and_init_match_hand_built() -> None:
    for act, norm in [(nn.SiLU, True), (nn.ReLU, False), (nn.Mish, False), (nn.SiLU, False)]:
        torch.manual_seed(0)
        new = mlp(7, [16, 16, 12], 5, act=act, norm=norm)
        torch.manual_seed(0)
        old = _hand_built(7, [16, 16, 12], 5, act, norm)
        assert list(new.state_dict()) == list(old.state_dict())
        assert all(torch.equal(a, b) for a, b in zip(new.state_dict().values(), old.state_dict().values()))
        x = torch.randn(3, 2, 7)  # leading dims kept: (3, 2, 7) -> (3, 2, 5)
        assert new(x).shape == (3, 2, 5) and torch.equal(new(x), old(x))
