"""The ``flowfield`` method's returned motion against the dataset's true displacement (issue 20, part 1).

A plain measurement script (not part of the test suite; the method itself
never sees the truth)::

    PYTHONPATH=. .venv/bin/python benchmarks/flowfield_motion.py --dataset poiseuille [--set key=value ...]

It builds (or reuses) the quick entry of the dataset under ``--data`` (the
``lab`` imaging of ``bench run``, binning 4), runs ``flowfield`` with its quick
profile and the ``--set`` overrides, interpolates the returned forward
displacement trilinearly at the beamlets' centre lines at t₀ (every eval
z-slice whose moved point stays inside the box) and prints the velocity
error, % of the largest true |u| there: the rms of u (streamwise), of v,
the mean of u (bias); once for the motion the method started from
(``info["starting_motion_um"]``, uniform per z-node) and once for the
returned one; plus the wall time and the 1-minute load average.

``--start truth`` (a diagnostic with the truth, never a method's input)
replaces the method's starting motion by the true backward displacement at
the control nodes, so the joint stage starts at the answer: whether it stays
there (the limit is the start) or leaves it (the limit is the model or the
loss) separates the two. ``--hold-motion`` keeps the starting motion fixed
in the joint stage (only E₀ and the signal ratio train), so the held-out
projection NRMSE of the joint stage, printed at its first and its best
evaluation, compares a motion held at the start with one left free.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from bench.core import threads
from bench.core.params import parse_assignments
from bench.core.problem import EvalGrid
from bench.core.registry import default_registry
from bench.neural.motion import MotionGrid
from bench.run.plan import PROBLEM_PROFILES
from bench.simulation.presets import with_preset
from bench.store.datasets import ensure_dataset
from bench.store.loading import load_case


def centre_lines(truth, grid: EvalGrid) -> np.ndarray:
    """(N, 3) µm: every beamlet's axis at t₀ at each eval z whose moved point lies inside the box."""
    z = grid.axis_um("z")
    points = np.concatenate([np.stack([*b.centre_um(z), z], axis=1) for b in truth.beamlets])
    moved = truth.flow_map(points, 0, 1)
    inside = np.all([(moved[:, a] > lo) & (moved[:, a] < hi) for a, (lo, hi) in enumerate(grid.bounds_um)], axis=0)
    return points[inside]


def sample(displacement: np.ndarray, grid: EvalGrid, points_um: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of a (nz, ny, nx, 3) field on ``grid``'s voxel centres at points (N, 3) µm."""
    axes = (grid.axis_um("z"), grid.axis_um("y"), grid.axis_um("x"))
    clipped = np.stack([np.clip(points_um[:, 2 - i], a[0], a[-1]) for i, a in enumerate(axes)], axis=1)
    return RegularGridInterpolator(axes, displacement)(clipped)


def true_start(truth, shape: tuple[int, int, int], bounds_um) -> np.ndarray:
    """(1, 3, gz, gy, gx) µm: the true backward displacement of pair 0 → 1 at the motion grid's nodes, d(x) =
    x − X₀(x) with X₀ where the material at x at t₁ was at t₀ (the nodes span the box, first and last on its
    faces)."""
    axes = [np.linspace(lo, hi, n) for (lo, hi), n in zip(bounds_um, shape[::-1])]  # x, y, z
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    nodes = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    backward = nodes - truth.flow_map(nodes, 1, 0)
    return backward.T.reshape(1, 3, *shape)


def errors(measured: np.ndarray, true: np.ndarray) -> str:
    u_max = float(np.abs(true[:, 0]).max())
    diff = measured - true
    rms = 100 * np.sqrt(np.mean(diff[:, :2] ** 2, axis=0)) / u_max
    return (f"u rms {rms[0]:.2f} %, v rms {rms[1]:.2f} %, u bias {100 * diff[:, 0].mean() / u_max:+.2f} % of "
            f"u_max (true max |dx| {u_max:.1f} µm)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", default="poiseuille")
    parser.add_argument("--data", default="data", help="dataset folder (default data/)")
    parser.add_argument("--set", action="append", default=[], help="flowfield parameter override key=value")
    parser.add_argument("--start", choices=("method", "truth"), default="method",
                        help="starting motion: the method's own (default) or the truth's (a diagnostic)")
    parser.add_argument("--hold-motion", action="store_true", help="keep the starting motion fixed (a diagnostic)")
    args = parser.parse_args()
    threads.apply()
    registry = default_registry()
    overrides = with_preset(registry.get("datasets", args.dataset), {}, "lab")
    path = ensure_dataset(args.dataset, root=Path(args.data), overrides=overrides, profile="quick", progress=False)
    problem, truth = load_case(path, binning=PROBLEM_PROFILES["quick"]["binning"])
    cls = registry.get("methods", "flowfield")
    method = cls(cls.make_params("quick", parse_assignments(args.set)))
    if args.start == "truth":
        start = true_start(truth, tuple(method.params.motion_shape), problem.eval_grid.bounds_um)
        method.starting_motion = lambda volumes, grid: (start, np.zeros((1, start.shape[2]), dtype=bool))
    if args.hold_motion:
        set_um = MotionGrid.set_um

        def set_and_hold(grid: MotionGrid, values_um: np.ndarray) -> None:
            set_um(grid, values_um)
            grid.control.requires_grad_(False)  # Adam skips a parameter without a gradient

        MotionGrid.set_um = set_and_hold
    load = os.getloadavg()[0]
    tic = time.perf_counter()
    recon = method.reconstruct(problem, progress=lambda *_: None)
    wall = time.perf_counter() - tic
    points = centre_lines(truth, problem.eval_grid)
    true = truth.displacement_um(points)
    grid = EvalGrid(recon.displacement_um.shape[1:4], problem.eval_grid.bounds_um)
    start = np.array(recon.info["starting_motion_um"])[0]  # (2, gz) µm, uniform in x and y
    nodes = np.linspace(*problem.eval_grid.bounds_um[2], start.shape[1])
    started = np.stack([np.interp(points[:, 2], nodes, start[0]), np.interp(points[:, 2], nodes, start[1])], axis=1)
    print(f"{args.dataset}, {len(points)} centre-line points, sets {args.set}")
    print(f"  start:    {errors(started, true[:, :2])}")
    print(f"  returned: {errors(sample(recon.displacement_um[0], grid, points)[:, :2], true[:, :2])}")
    joint = recon.history[(recon.history["stage"] == "joint") & recon.history["proj_nrmse"].notna()]
    heldout = joint.groupby("iteration")["proj_nrmse"].mean()
    print(f"  joint stage's held-out projection NRMSE: {heldout.iloc[0]:.5f} at its first evaluation (iteration "
          f"{heldout.index[0]}), "
          f"{heldout.min():.5f} at its best (iteration {heldout.idxmin()})")
    print(f"  signal ratio {recon.info['signal_ratios'][1:]}, inversion residual "
          f"{recon.info['inversion_residual_um']:.2e} µm, iterations {recon.iterations} (best per instant "
          f"{[s['best_iteration'] for s in recon.info['scalar_stage']]}, joint {recon.info['best_iteration']})")
    print(f"  wall {wall:.1f} s, train {recon.info['train_s']:.1f} s; 1-min load {load:.2f} before, "
          f"{os.getloadavg()[0]:.2f} after")


if __name__ == "__main__":
    main()
