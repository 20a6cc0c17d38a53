"""The total-variation term of the neural fields' loss on fields whose variation is known."""

from __future__ import annotations

import pytest
import torch

from bench.core.errors import ParameterError
from bench.neural.regularisation import CUBE_SIDE, TotalVariation
from bench.neural.train import TrainingParams

BOUNDS = ((-900.0, 900.0), (-600.0, 600.0), (-300.0, 300.0))
PITCH = (24.0, 20.0, 12.0)


def _tv(field, weight: float = 2.0) -> float:
    term = TotalVariation(weight, BOUNDS, PITCH, torch.tensor([0.0, 0.1]))
    return float(term(field, torch.Generator().manual_seed(0)))


def test_a_constant_field_has_none_and_a_ramp_its_slope_times_the_pitch():
    assert _tv(lambda points, t: torch.full((len(points),), 3.0)) == 0.0
    assert _tv(lambda points, t: points[:, 0] / 100.0) == pytest.approx(2.0 * PITCH[0] / 100.0, rel=1e-5)
    assert _tv(lambda points, t: points[:, 2] / 100.0 + t) == pytest.approx(2.0 * PITCH[2] / 100.0, rel=1e-4)


def test_the_cubes_lie_in_the_box_at_the_pitch():
    seen = []

    def field(points, t):
        seen.append(points)
        return points.sum(dim=1)

    _tv(field)
    points = seen[0].reshape(-1, CUBE_SIDE, CUBE_SIDE, CUBE_SIDE, 3)
    for axis, (lo, hi) in enumerate(BOUNDS):
        assert float(points[..., axis].min()) >= lo and float(points[..., axis].max()) <= hi
    assert torch.allclose(points[:, 1, 0, 0, 0] - points[:, 0, 0, 0, 0], torch.tensor(PITCH[0]))


def test_a_negative_weight_is_refused():
    with pytest.raises(ParameterError, match="tv_weight must be a number ≥ 0"):
        TrainingParams(tv_weight=-0.1)
