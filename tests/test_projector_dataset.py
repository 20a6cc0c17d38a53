"""The projector against the dataset: projecting the analytic ground truth gives the Monte Carlo views."""

import numpy as np
import pytest

from bench.store import datasets as dataset_store
from bench.store import loading
from bench.recon.classical import isotropic_nz, resample
from bench.recon.projector import ShiftAddProjector

# Stated tolerance: after one least-squares gain, the projected ground truth
# differs from the 70 000-point-per-beamlet Monte Carlo views (binned 4×) by
# less than 1.5 % of their range (measured: 0.43 % at t0 and 0.45 % at t1;
# Monte Carlo noise, trilinear resampling of a 16 µm truth grid and
# nearest-pixel splatting all contribute).
NRMSE_TOLERANCE = 0.015


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    path = dataset_store.ensure_dataset("poiseuille", root=root, overrides={"grid": 96}, progress=False)
    return loading.load_case(path, views=(1, 5, 10, 12, 19), binning=4)


@pytest.mark.parametrize("instant", [0, 1])
def test_projected_ground_truth_matches_monte_carlo_views(case, instant):
    problem, truth = case
    geometry = problem.geometry
    projector = ShiftAddProjector(geometry, isotropic_nz(geometry, problem.eval_grid.bounds_um),
                                  bounds_um=problem.eval_grid.bounds_um)
    volume = resample(truth.volumes[instant], problem.eval_grid, projector.grid)
    predicted = projector.forward(volume.astype(np.float32))
    measured = problem.images[instant]
    gain = float(np.vdot(predicted, measured) / np.vdot(predicted, predicted))
    nrmse = np.sqrt(np.mean((gain * predicted - measured) ** 2)) / np.ptp(measured)
    assert nrmse < NRMSE_TOLERANCE
    # The gain is the physical one: voxel values × slice thickness (µm) × 4 × 4 summed pixels.
    dz = projector.grid.spacing_um[2]
    assert gain == pytest.approx(dz * 16, rel=0.03)  # measured 1.6 % high
