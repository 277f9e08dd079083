"""The one MLP builder (layout, state_dict keys and initialisation equal to the hand-built Sequential) and Mish."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from diwa.nn import MISH_LINEAR_ABOVE, Mish, mish, mlp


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


def _value_and_slope(fn, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    x = x.clone().requires_grad_()
    y = fn(x)
    (slope,) = torch.autograd.grad(y.sum(), x)
    return y.detach(), slope


def test_mish_and_its_slope_are_torchs_to_float_noise() -> None:
    x = torch.cat([torch.linspace(-60, 60, 12001), torch.randn(4000) * 3])
    for dtype, tol in ((torch.float32, 2e-6), (torch.float64, 1e-14)):
        (y, slope), (y_ref, slope_ref) = _value_and_slope(mish, x.to(dtype)), _value_and_slope(F.mish, x.to(dtype))
        torch.testing.assert_close(y, y_ref, rtol=tol, atol=tol)
        torch.testing.assert_close(slope, slope_ref, rtol=tol, atol=tol)
    small = torch.tensor([-20.0, -10.0, -5.0])  # tiny values keep their relative precision
    torch.testing.assert_close(mish(small), F.mish(small), rtol=1e-6, atol=0)
    assert torch.autograd.gradcheck(mish, (torch.randn(64, dtype=torch.float64, requires_grad=True) * 6,))


def test_mish_is_the_identity_above_the_clamp_and_finite_everywhere() -> None:
    big = torch.tensor([MISH_LINEAR_ABOVE + 1, 100.0, 1e30, 3e38])
    y, slope = _value_and_slope(mish, big)
    assert torch.equal(y, big) and torch.equal(slope, torch.ones(4))
    y, slope = _value_and_slope(mish, torch.tensor([-1e30, -100.0]))
    assert torch.isfinite(y).all() and torch.isfinite(slope).all() and y.abs().max() < 1e-30


def test_mish_computes_the_same_floats_with_and_without_autograd() -> None:
    x = torch.randn(300, 17) * 4
    with torch.no_grad():
        y_no_grad = Mish()(x)
    assert torch.equal(y_no_grad, _value_and_slope(mish, x)[0])  # PPO's rollout and update see one function
