"""Diffusion Policy's activation, diwa's Mish: torch's F.mish to float noise, identity above its clamp, one function."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from diwa.policy.backbones import MISH_LINEAR_ABOVE, Mish, mish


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
