"""The trivial baselines: what they compute, and that they stay the floor of the headline metrics."""

from __future__ import annotations

import numpy as np
import pytest

from bench.core.errors import ParameterError
from bench.scoring.evaluation import Evaluator
from bench.core.geometry import FIMicGeometry
from bench.core.problem import Beamlet, EvalGrid, Problem
from bench.recon.projector import ShiftAddProjector
from bench.core.registry import default_registry
from bench.core.truth import Truth

GEOMETRY = FIMicGeometry.default().binned(8).subset([1, 3, 6, 8, 10, 12, 14, 17, 19])
GRID = EvalGrid((15, 57, 57))  # the projector's isotropic grid at binning 8
BEAMLETS = tuple(Beamlet(x, y) for y in (-250.0, 250.0) for x in (-500.0, 0.0, 500.0))


def _volume(shear_um_per_um: float) -> np.ndarray:
    """Gaussian beamlets along z, sheared along x by ``shear``·z (a tilted, moved beamlet at t₁)."""
    points = GRID.points_um()
    sigma = 90.0 / 2.3548
    field = np.zeros(GRID.shape)
    for b in BEAMLETS:
        dx = points[..., 0] - b.x_um - shear_um_per_um * points[..., 2]
        field += np.exp(-(dx**2 + (points[..., 1] - b.y_um) ** 2) / (2 * sigma**2))
    return field.astype(np.float32)


@pytest.fixture(scope="module")
def case() -> tuple[Problem, Truth]:
    projector = ShiftAddProjector(GEOMETRY, GRID.shape[0])
    truth = np.stack([_volume(0.0), _volume(0.2)])
    images = np.stack([projector.forward(v) for v in truth])
    problem = Problem("sheared", GEOMETRY, images, np.array([0.0, 0.1]), GRID)
    return problem, Truth(truth, BEAMLETS, lambda p, i, j: p + (j - i) * np.stack([0.2 * p[:, 2], 0 * p[:, 2], 0 * p[:, 2]], axis=1))


def _method(name: str, **overrides):
    cls = default_registry().get("methods", name)
    return cls(cls.make_params("quick", overrides))


def test_zsmear_is_the_centre_view_constant_along_z(case):
    problem, _ = case
    recon = _method("zsmear").reconstruct(problem)
    volume = recon.volumes[1]
    inner = volume[:, 10:-10, 10:-10]
    assert np.allclose(inner, inner[:1], rtol=1e-5, atol=1e-6 * inner.max())  # view 10 looks along z
    assert recon.iterations == 1 and list(recon.history["instant"]) == [0, 1]


def test_backprojection_spreads_each_view_and_needs_views_of_the_problem(case):
    problem, _ = case
    every = _method("backprojection").reconstruct(problem).volumes
    one = _method("backprojection", views="10").reconstruct(problem).volumes
    np.testing.assert_allclose(one, _method("zsmear").reconstruct(problem).volumes)
    assert not np.allclose(every, one)
    with pytest.raises(ParameterError, match="views \\[2\\] are not in this problem"):
        _method("backprojection", views="2,10").reconstruct(problem)


def test_constant_carries_the_measured_intensity(case):
    problem, _ = case
    volumes = _method("constant").reconstruct(problem).volumes
    assert np.ptp(volumes[0]) == 0 and volumes[0, 0, 0, 0] > 0


def test_baselines_are_the_floor_of_sart_on_the_moved_instant(case):
    """On the sheared instant the z-smear is wrong where the beamlets are; SART, with all views, is not."""
    problem, truth = case
    metrics = [default_registry().get("metrics", m)() for m in ("beamlet_mask", "velocity")]
    scores = {}
    for name in ("sart", "zsmear", "backprojection", "constant"):
        volumes = _method(name).reconstruct(problem).volumes
        scores[name] = Evaluator(metrics, problem, truth).score(volumes).per_instant[1]
    for baseline in ("zsmear", "backprojection", "constant"):
        assert scores["sart"]["mask_nrmse"] < scores[baseline]["mask_nrmse"], baseline
    assert scores["sart"]["velocity_rejected_frac"] == 0
    for baseline in ("zsmear", "backprojection"):
        # A baseline's estimate is worse, or (the z-smear of a sheared beamlet is one wide blur) rejected.
        worse = scores["sart"]["velocity_rms_pct"] < scores[baseline]["velocity_rms_pct"]
        assert worse or scores[baseline]["velocity_rejected_frac"] > 0.5, (baseline, scores[baseline])
    assert default_registry().get("methods", "zsmear").baseline and not default_registry().get("methods", "sart").baseline
