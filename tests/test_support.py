"""Pessimism about imagined successes: SuccessSupport pays a success only near where a real one was seen."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from diwa.imagination.support import SuccessSupport, success_positions


def test_a_success_near_a_real_one_counts_and_one_beside_the_button_does_not() -> None:
    button = np.array([[-0.25, -0.05, 0.025], [-0.245, -0.052, 0.03]])  # where demos pressed it
    support = SuccessSupport(button, radius=0.02, position=slice(1, 4))  # EE xyz at state dims 1..3
    states = torch.zeros(3, 6)
    states[0, 1:4] = torch.tensor([-0.25, -0.045, 0.028])  # on the button: in the data's support
    states[1, 1:4] = torch.tensor([-0.21, -0.05, 0.017])  # 4 cm beside it, pressing the table
    states[2, 1:4] = torch.tensor([0.25, 0.2, 0.2])  # across the table
    assert support(states).tolist() == [True, False, False]
    assert float(support.distance(states)[1]) == pytest.approx(np.sqrt(0.035**2 + 0.002**2 + 0.013**2), abs=1e-6)  # to the second demo press


def test_success_positions_keep_the_frames_the_oracle_marks() -> None:
    obs = [{"proprio": np.arange(12, dtype=np.float32).reshape(3, 4)}, {"proprio": np.ones((2, 4), np.float32)}]
    picked = success_positions(obs, [np.array([False, True, True]), np.array([False, False])], "proprio")
    np.testing.assert_array_equal(picked, [[4, 5, 6], [8, 9, 10]])


def test_bad_support_is_refused() -> None:
    with pytest.raises(ValueError, match="M >= 1, 3"):
        SuccessSupport(np.zeros((0, 3)), 0.02, slice(0, 3))
    with pytest.raises(ValueError, match="radius"):
        SuccessSupport(np.zeros((1, 3)), 0.0, slice(0, 3))
