"""mte_sart's pieces: the field from sparse slice estimates, the warps (backward map and its inverse), the rounds."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import ndimage

from bench.core.errors import ParameterError
from bench.core.motion import check_displacement
from bench.core.problem import Beamlet, EvalGrid
from bench.core.registry import default_registry
from bench.recon.motion_tracking import combined_starts, displacement_field, warp_back, warp_forward
from test_classical import NZ, Recorder, _problem

GRID = EvalGrid((20, 64, 64))  # 24 µm lateral, 90 µm in z
BEAMLETS = [Beamlet(-250.0, 0.0), Beamlet(250.0, 0.0)]


def _blob(grid: EvalGrid, centre_um=(0.0, 0.0, 0.0), sigma_um=(80.0, 80.0, 240.0)) -> np.ndarray:
    points = grid.points_um()
    r2 = sum(((points[..., a] - centre_um[a]) / sigma_um[a]) ** 2 for a in range(3))
    return np.exp(-r2 / 2).astype(np.float32)


def test_the_field_interpolates_each_beamlet_along_z_and_keeps_its_value_on_its_axis():
    z = GRID.axis_um("z")
    rows = []
    for b, dx in ((0, lambda z: 40 + 0.01 * z), (1, lambda z: 0 * z - 10)):
        for k, zk in enumerate(z):
            rows.append({"beamlet": b, "z_um": zk, "dx_um": dx(zk), "dy_um": 5.0 * b, "has_beamlet": True,
                         "valid": k % 3 != 1 and 2 <= k <= 17})  # gaps and missing ends
    field = displacement_field(pd.DataFrame(rows), BEAMLETS, GRID)
    assert field.shape == (*GRID.shape, 3) and field.dtype == np.float32
    col0 = int(np.argmin(np.abs(GRID.axis_um("x") + 250)))
    row = int(np.argmin(np.abs(GRID.axis_um("y"))))  # the voxel centre 12 µm from the axis
    inner = slice(2, 18)
    assert np.allclose(field[inner, row, col0, 0], 40 + 0.01 * z[inner], atol=0.05)  # linear: interpolation exact
    assert np.allclose(field[:2, row, col0, 0], 40 + 0.01 * z[2], atol=0.05)  # the end value held beyond
    col1 = int(np.argmin(np.abs(GRID.axis_um("x") - 250)))
    assert np.allclose(field[:, row, col1, :2], [-10.0, 5.0], atol=0.05)
    assert np.all(field[..., 2] == 0)  # slice-wise correlation does not measure w
    midway = field[:, row, int(np.argmin(np.abs(GRID.axis_um("x")))), 0]
    assert np.all((midway > -10) & (midway < 40 + 0.01 * z.max()))  # between the two beamlets' values


def test_no_valid_slice_gives_a_zero_field():
    table = pd.DataFrame({"beamlet": [0], "z_um": [0.0], "dx_um": [5.0], "dy_um": [0.0], "has_beamlet": [True],
                          "valid": [True]})  # one slice is not a profile
    assert not displacement_field(table, BEAMLETS[:1], GRID).any()


@pytest.mark.parametrize("d, tolerance", [
    ((48.0, -24.0, 90.0), 1e-5),  # whole voxels: exact
    ((30.0, -12.0, 45.0), 0.05),  # between voxels: trilinear on 24 µm, 90 µm voxels (σ 80, 240 µm)
])
def test_warp_back_and_forward_undo_a_uniform_displacement(d, tolerance):
    earlier, later = _blob(GRID), _blob(GRID, d)
    field = np.broadcast_to(np.array(d), (*GRID.shape, 3)).astype(np.float32)
    inner = (slice(1, -1), slice(2, -2), slice(2, -2))  # where X ± d stays inside the box
    assert np.abs(warp_back(later, field, GRID) - earlier)[inner].max() < tolerance
    assert np.abs(warp_forward(earlier, field, GRID, 0) - later)[inner].max() < tolerance


def test_the_warps_in_z_blocks_equal_the_whole_grid_formula():
    """GRID's 20 slices make two blocks (16 + 4); a field varying in z crosses the block boundary."""
    assert GRID.z_blocks() == [slice(0, 16), slice(16, 20)]
    points = GRID.points_um()
    field = np.zeros((*GRID.shape, 3), np.float32)
    field[..., 0] = 40.0 * np.cos(points[..., 2] / 300.0)
    field[..., 2] = 30.0 * np.sin(points[..., 0] / 400.0)
    volume = _blob(GRID, (100.0, 0.0, 50.0))
    index = GRID.voxel_coordinates(points + field)
    whole = ndimage.map_coordinates(volume, index, order=1, mode="nearest")
    np.testing.assert_allclose(warp_back(volume, field, GRID), whole, atol=1e-6)
    source = points - field
    for _ in range(2):
        source = points - np.stack([ndimage.map_coordinates(field[..., c], GRID.voxel_coordinates(source), order=1,
                                                            mode="nearest") for c in range(3)], axis=-1)
    whole = ndimage.map_coordinates(volume, GRID.voxel_coordinates(source), order=1, mode="nearest")
    np.testing.assert_allclose(warp_forward(volume, field, GRID, 2), whole, atol=1e-6)


def test_the_inverse_iterations_correct_the_backward_map_of_a_stretch():
    """d = c·x: the forward warp's source is X/(1 + c); the plain X − d(X) = X(1 − c) errs by c²X."""
    c = 0.2  # at x = 600 µm the plain map's source is 24 µm off; after k steps c^(k+2)·X
    field = np.zeros((*GRID.shape, 3), np.float32)
    field[..., 0] = c * GRID.points_um()[..., 0]
    earlier = _blob(GRID, (500.0, 0.0, 0.0), (60.0, 60.0, 240.0))
    later = _blob(GRID, (500.0 * (1 + c), 0.0, 0.0), (60.0 * (1 + c), 60.0, 240.0))  # the stretched blob
    errors = [np.abs(warp_forward(earlier, field, GRID, k) - later).max() for k in (0, 1, 2)]
    assert errors[0] > 0.2 and errors[1] < 0.05 and errors[2] < 0.015  # 0.013: trilinear


def test_combined_starts_of_a_consistent_pair_are_the_volumes_themselves():
    d = np.array([48.0, 0.0, 0.0])
    volumes = [_blob(GRID), _blob(GRID, d)]
    field = np.broadcast_to(d, (*GRID.shape, 3)).astype(np.float32)
    starts = combined_starts(volumes, [field], GRID, 2)
    for start, own in zip(starts, volumes):
        assert np.abs(start - own).max() < 0.02


def _mte(**overrides):
    cls = default_registry().get("methods", "mte_sart")
    return cls(cls.make_params("quick", {"nz": NZ, "holdout_fraction": 0.07, **overrides}))


def test_mte_sart_returns_volumes_and_the_displacement_of_the_phantom():
    problem, _, _ = _problem(shifts_um=(0.0, 48.0))
    monitor = Recorder()
    recon = _mte(rounds=2, iterations=8).reconstruct(problem, monitor=monitor)
    field = check_displacement(recon.displacement_um, 2, problem.eval_grid, "mte_sart")
    assert field.shape == (1, *problem.eval_grid.shape, 3)
    x = problem.eval_grid.axis_um("x")
    y = problem.eval_grid.axis_um("y")
    on_axis = field[0, 2:-2, int(np.argmin(np.abs(y - 250))), int(np.argmin(np.abs(x))), 0]
    assert np.allclose(on_axis, 48.0, atol=4.0)  # the central beamlet's shift, 36 µm voxels
    assert [r["round"] for r in recon.info["rounds"]] == [1, 2]
    iterations = [i for i, _ in monitor.iterates]
    assert iterations == sorted(iterations) and len(set(iterations)) == len(iterations)  # numbered across rounds
    history = recon.history
    assert not history.duplicated(["iteration", "instant"]).any() and set(history["round"]) == {1, 2}
    returned = [v for i, v in monitor.iterates if i == recon.info["best_iteration"]]
    assert returned and np.array_equal(returned[-1], recon.volumes)  # the returned stack was scored


@pytest.mark.parametrize("overrides", [{"rounds": 0}, {"inverse_iterations": -1}, {"relaxation": 2.0}])
def test_bad_parameters_raise(overrides):
    cls = default_registry().get("methods", "mte_sart")
    with pytest.raises(ParameterError):
        cls.make_params("paper", overrides)
