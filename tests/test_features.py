"""Three-component displacement of point-like features: known 3-D shifts, beamlet ends, bad settings."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import erf

from bench.core.errors import ParameterError
from bench.scoring.evaluation import Scoring
from bench.scoring.features import FeatureSettings, feature_displacements, feature_errors
from bench.core.geometry import FIMicGeometry
from bench.core.problem import Beamlet, EvalGrid, Problem
from bench.core.registry import default_registry
from bench.core.truth import Truth

GRID = EvalGrid((60, 64, 64))  # 24 µm lateral, 30 µm axial voxels
SIGMA = 90.0 / 2.3548
BEAMLETS = (Beamlet(-250.0, 0.0), Beamlet(250.0, 0.0))
HALF_LENGTH = 300.0


def _finite(shift_um=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Two beamlets of length 600 µm with smooth (erf) ends, moved by ``shift_um`` (x, y, z)."""
    p = GRID.points_um() - np.asarray(shift_um)
    z = p[..., 2]
    along = 0.5 * (erf((z + HALF_LENGTH) / (SIGMA * math.sqrt(2))) - erf((z - HALF_LENGTH) / (SIGMA * math.sqrt(2))))
    field = sum(np.exp(-((p[..., 0] - b.x_um) ** 2 + (p[..., 1] - b.y_um) ** 2) / (2 * SIGMA**2)) for b in BEAMLETS)
    return (field * along).astype(np.float32)


def test_known_subvoxel_3d_shift_of_beamlet_ends_is_recovered():
    shift = np.array([37.0, -11.0, 23.0])  # µm: 1.5, 0.46, 0.77 voxels
    truth = Truth(np.stack([_finite(), _finite(shift)]), BEAMLETS, z_range_um=(-HALF_LENGTH, HALF_LENGTH))
    features = truth.point_features_um(GRID)
    assert features.shape == (4, 3)  # two ends of each beamlet
    table = feature_displacements(truth.volumes[0], truth.volumes[1], GRID, features, 90.0,
                                  true_displacement_um=lambda p: np.tile(shift, (len(p), 1)))
    assert table["valid"].all()
    errors = feature_errors(table)
    assert errors["displacement3d_rms_um"] < 3.0 and errors["displacement3d_w_rms_um"] < 3.0
    assert errors["displacement3d_rejected_frac"] == 0


def test_the_metric_scores_reconstruction_and_truth_and_is_undefined_without_features():
    shift = np.array([40.0, 0.0, -30.0])
    volumes = np.stack([_finite(), _finite(shift)])
    geometry = FIMicGeometry.default().binned(8)
    images = np.zeros((2, 19, geometry.ei_size_px, geometry.ei_size_px), np.float32)
    problem = Problem("finite", geometry, images, np.array([0.0, 0.1]), GRID)
    metric = default_registry().get("metrics", "displacement3d")()
    finite = Truth(volumes, BEAMLETS, lambda p, i, j: p + (j - i) * shift, (-HALF_LENGTH, HALF_LENGTH))
    values, table = metric.compute_pair(volumes, Scoring(problem, finite, volumes))
    assert values["displacement3d_rms_um"] < 3.0 and values["truth_displacement3d_rms_um"] < 3.0
    assert set(table["source"]) == {"recon", "truth"}
    smeared = np.broadcast_to(volumes.mean(axis=1, keepdims=True), volumes.shape).copy()  # a z-smear: no w
    worse, _ = metric.compute_pair(smeared, Scoring(problem, finite, smeared))
    assert not worse["displacement3d_rms_um"] < 10.0  # NaN (rejected) or a large error
    through = Truth(volumes, BEAMLETS, lambda p, i, j: p, (-900.0, 900.0))
    values, table = metric.compute_pair(volumes, Scoring(problem, through, volumes))
    assert all(math.isnan(v) for v in values.values()) and table.empty


def test_bad_settings_are_parameter_errors():
    with pytest.raises(ParameterError, match="displacement3d"):
        FeatureSettings(search_fwhm=0)
    with pytest.raises(ParameterError, match="min_peak"):
        FeatureSettings(min_peak=2)
