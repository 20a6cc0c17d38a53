"""The joint scalar-and-motion field (``flowfield``, bench/neural/motion.py): warp, inversion, recovered motion."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bench.core.errors import ParameterError
from bench.core.problem import EvalGrid
from bench.core.registry import discover, ROOT
from bench.neural.motion import (MotionGrid, WarpedField, bending_energy, forward_displacements, median_outliers,
                                slab_shifts)
from test_training import BEAMLETS_UM, SHIFT_UM, TINY, tiny_case

BOX = ((-768.0, 768.0), (-768.0, 768.0), (-900.0, 900.0))


def linear_motion(matrices: list[np.ndarray], offsets: list[np.ndarray], shape=(5, 4, 3)) -> MotionGrid:
    """Backward maps d_k(x) = A_k·x + b_k (µm), exact on the trilinear control grid."""
    motion = MotionGrid(len(matrices), shape, BOX, unit_um=50.0)
    z, y, x = (np.linspace(lo, hi, n) for (lo, hi), n in zip(BOX[::-1], shape))
    points = np.stack(np.meshgrid(x, y, z, indexing="ij"), axis=-1).transpose(2, 1, 0, 3)  # (gz, gy, gx, 3)
    values = np.stack([(points @ a.T + b).transpose(3, 0, 1, 2) for a, b in zip(matrices, offsets)])
    motion.set_um(values)
    return motion


def test_the_control_grid_reproduces_a_linear_displacement_and_its_bending_energy_is_zero():
    a, b = np.array([[0.02, -0.01, 0.03], [0.0, -0.02, 0.01], [0.01, 0.0, 0.02]]), np.array([30.0, -10.0, 5.0])
    motion = linear_motion([a], [b])
    points = np.random.default_rng(0).uniform([-700, -700, -850], [700, 700, 850], (200, 3))
    d = motion(torch.from_numpy(points).float(), 0).detach().numpy()
    np.testing.assert_allclose(d, points @ a.T + b, atol=2e-3)
    assert float(bending_energy(motion.control.detach())) < 1e-10


def test_the_backward_map_is_inverted_to_the_forward_pair_displacements():
    """d₁ = A₁x + b₁, d₂ = A₂x + b₂: the forward displacements are (I − A)⁻¹-solutions, for pairs 0→1 and 1→2."""
    a1, b1 = np.diag([-0.08, -0.05, -0.1]) + 0.02 * np.eye(3)[[1, 2, 0]], np.array([20.0, -15.0, 8.0])
    a2, b2 = np.diag([-0.15, -0.1, -0.12]), np.array([45.0, -25.0, 10.0])
    motion = linear_motion([a1, a2], [b1, b2])
    grid = EvalGrid((8, 7, 6), BOX)
    forward, residual = forward_displacements(motion, grid)
    assert forward.shape == (2, 8, 7, 6, 3) and forward.dtype == np.float32
    x = grid.points_um().reshape(-1, 3)
    x0 = x  # t₀ positions of the t₀ voxel centres
    x1 = np.linalg.solve(np.eye(3) - a1, (x0 + b1).T).T  # x₁ − d₁(x₁) = x₀
    x0_of_t1 = x - (x @ a1.T + b1)  # t₀ positions of the t₁ voxel centres
    x2 = np.linalg.solve(np.eye(3) - a2, (x0_of_t1 + b2).T).T  # x₂ − d₂(x₂) = x₀
    lo, hi = np.array([b[0] for b in BOX]), np.array([b[1] for b in BOX])
    for pair, target in ((0, x1), (1, x2)):
        inside = np.all((target > lo) & (target < hi), axis=1)  # the grid clamps d outside the box
        assert inside.mean() > 0.5
        np.testing.assert_allclose(forward[pair].reshape(-1, 3)[inside], (target - x)[inside], atol=1e-2)
    assert residual < 1e-2


def test_the_warped_field_is_the_scalar_field_moved_and_scaled():
    def scalar(points: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        assert bool((t == 0).all())  # E₀ is always asked at t₀
        return torch.exp(-((points[:, 0] - 100.0) ** 2) / 5e3)

    motion = linear_motion([np.zeros((3, 3))], [np.array([40.0, 0.0, 0.0])])
    warped = WarpedField(scalar, motion, torch.tensor([0.0, 1.0]))
    with torch.no_grad():
        warped.log_ratio.fill_(np.log(0.8))
    x = torch.linspace(-300, 500, 81)
    points = torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], dim=1)
    both = torch.cat([points, points])
    values = warped(both, torch.cat([torch.zeros(81), torch.ones(81)])).detach()
    np.testing.assert_allclose(values[:81], scalar(points, torch.zeros(81)), rtol=1e-6)
    np.testing.assert_allclose(values[81:], 0.8 * scalar(points - torch.tensor([40.0, 0, 0]), torch.zeros(81)),
                               rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(warped.ratios.detach(), [1.0, 0.8], rtol=1e-6)


def test_slab_shifts_recover_a_depth_dependent_shift_of_a_volume():
    grid = EvalGrid((16, 48, 48), BOX)
    points = grid.points_um()
    shift = lambda z: 60.0 * (1 - (z / 900.0) ** 2)  # noqa: E731 -- Poiseuille-like, µm along x

    def blobs(dx):
        return sum(np.exp(-((points[..., 0] - x - dx) ** 2 + (points[..., 1] - y) ** 2) / (2 * 40.0**2))
                   for x, y in ((-300.0, 200.0), (250.0, -100.0)))

    moved = blobs(shift(points[..., 2]))
    found, replaced = slab_shifts(blobs(0.0), moved, grid, 5)
    nodes = np.linspace(-900, 900, 5)
    # The hat-weighted slab mean of a curved shift is its local average: within 4 µm (a sixth of a voxel) of it.
    np.testing.assert_allclose(found[1:-1, 0], shift(nodes[1:-1]), atol=4.0)
    np.testing.assert_allclose(found[:, 1], 0.0, atol=0.5)
    assert not replaced.any()
    with pytest.raises(ParameterError):
        slab_shifts(blobs(0.0)[1:], moved, grid, 5)


def test_a_slab_whose_tags_left_it_takes_its_neighbours_shift():
    """The stagnation jet carries the beamlets' upper ends out of the top slabs: there the later volume holds
    only noise, whose correlation peak lies anywhere; the node is replaced by its neighbours' shift."""
    grid = EvalGrid((16, 48, 48), BOX)
    points = grid.points_um()

    def beamlets(dx):
        return sum(np.exp(-((points[..., 0] - x - dx) ** 2 + (points[..., 1] - y) ** 2) / (2 * 40.0**2))
                   for x, y in ((-300.0, 200.0), (250.0, -100.0), (0.0, 350.0)))

    later = beamlets(50.0) * (points[..., 2] < 500.0)
    later += 0.02 * np.random.default_rng(0).standard_normal(grid.shape) * (points[..., 2] >= 500.0)
    found, replaced = slab_shifts(beamlets(0.0), later, grid, 9)
    assert replaced.tolist() == [False] * 7 + [True] * 2
    np.testing.assert_allclose(found[:, 0], 50.0, atol=2.0)
    np.testing.assert_allclose(found[:, 1], 0.0, atol=2.0)


def test_a_spreading_grid_of_beamlets_is_not_matched_to_itself_one_spacing_away():
    """The stagnation jet's 3 × 2 beamlets, 500 µm apart in a 1536 µm box, spread radially by 36 µm: a circular
    correlation matched them to themselves shifted by one spacing, wrapped around (−511 µm at every node)."""
    grid = EvalGrid((8, 48, 48), BOX)
    points = grid.points_um()

    def beamlets(spread):
        return sum(np.exp(-((points[..., 0] - x * spread) ** 2 + (points[..., 1] - y * spread) ** 2) / (2 * 38.0**2))
                   for x in (-500.0, 0.0, 500.0) for y in (-250.0, 250.0))

    found, replaced = slab_shifts(beamlets(1.0), beamlets(1.072), grid, 5)
    np.testing.assert_allclose(found, 0.0, atol=3.0)
    assert not replaced.any()


def test_the_median_test_flags_a_lone_outlier_and_not_a_smooth_profile():
    smooth = np.stack([np.linspace(0, 4, 9), np.zeros(9)], axis=1)
    assert not median_outliers(smooth, np.ones(9, dtype=bool)).any()
    jumped = smooth.copy()
    jumped[4, 1] = 12.0
    assert np.flatnonzero(median_outliers(jumped, np.ones(9, dtype=bool))).tolist() == [4]


@pytest.fixture(scope="module")
def flowfield():
    return discover([ROOT], use_entry_points=False).get("methods", "flowfield")


@pytest.mark.slow
def test_flowfield_recovers_a_uniform_shift_from_the_images(flowfield):
    """Two beamlets moved 60 µm along x (three views, binning 8, 32³): the returned motion within 6 µm of it.

    Slow: 400 training iterations, 2 min 5 s of CPU (18 min wall at load 6-7 on 2 shared cores)."""
    problem, _ = tiny_case()
    params = flowfield.make_params("paper", {**TINY, "scalar_iterations": 150, "iterations": 100,
                                             "lr_decay": 1.0, "motion_shape": (3, 3, 3), "holdout_patience": 0})
    recon = flowfield(params).reconstruct(problem, progress=lambda i, n: None)
    assert recon.volumes.shape == (2, 32, 32, 32) and recon.iterations == 400
    d = recon.displacement_um
    assert d.shape == (1, 32, 32, 32, 3) and d.dtype == np.float32
    grid = problem.eval_grid
    x, y = grid.axis_um("x"), grid.axis_um("y")
    for bx, by in BEAMLETS_UM:  # the motion along each beamlet's line, where the images constrain it
        i, j = int(np.argmin(np.abs(y - by))), int(np.argmin(np.abs(x - bx)))
        along = d[0, 4:-4, i, j]
        assert np.abs(along[:, 0] - SHIFT_UM).max() < 6.0
        assert np.abs(along[:, 1]).max() < 6.0
    assert recon.info["inversion_residual_um"] < 1e-2
    assert set(recon.history["stage"]) == {"scalar", "joint"}
    assert recon.history["iteration"].max() == 400


def test_flowfield_rejects_bad_parameters_and_a_single_instant(flowfield):
    for override in ({"motion_shape": (1, 3, 3)}, {"motion_shape": (3, 3)}, {"motion_init": "guess"},
                     {"bending": -1.0}, {"motion_unit_um": 0.0}, {"scalar_iterations": 0}):
        with pytest.raises(ParameterError):
            flowfield.make_params("quick", override)
    problem, _ = tiny_case()
    single = type(problem)("one", problem.geometry, problem.images[:1], problem.times_s[:1], problem.eval_grid)
    with pytest.raises(ParameterError, match="two instants"):
        flowfield(flowfield.make_params("quick", {})).reconstruct(single)
