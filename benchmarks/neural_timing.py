"""Seconds per FluidNeRF training iteration: hash reference, hash fast path, Fourier.

A plain script for figures and docs (not part of the test suite)::

    .venv/bin/python benchmarks/neural_timing.py [--iterations 10] [--fourier-iterations 3] \
        [--rays 2048 --samples 64]

Each iteration is :func:`bench.neural.train.training_step` at the thesis
sizes unless ``--rays`` / ``--samples`` say otherwise: 2048 rays × 64 samples (Table 3.1), the ``paper`` networks (hash:
Table 4.3, L = 12, F = 2, T = 2¹⁹, N 64…512, MLP 3 × 64; Fourier: 12
frequencies, MLP 12 × 400), Adam. The problem is the 19 default views at
binning 4 with uniform random pixel values: an iteration's cost does not
depend on them. One warm-up iteration (kernel compilation, first-touch
allocation) is not timed; the median over the timed iterations is printed,
with the 1-minute load average before and after.
"""

from __future__ import annotations

import argparse
import os
import platform

import numpy as np
import torch

from bench.core.geometry import FIMicGeometry
from bench.neural.field import seeded_field
from bench.neural.train import TrainingData, make_optimizer, training_step
from bench.core.problem import EvalGrid, Problem
from bench.core.registry import default_registry
from projector_timing import timings  # benchmarks/, the script's own folder

RAYS = 2048  # Table 3.1
SAMPLES = 64  # Table 3.1


def timing_problem(binning: int = 4) -> Problem:
    """19 views, 2 instants, random images on the default box (values do not matter for timing)."""
    geometry = FIMicGeometry.default().binned(binning)
    n = geometry.ei_size_px
    images = np.random.default_rng(0).random((2, len(geometry.view_numbers), n, n), dtype=np.float32)
    return Problem("timing", geometry, images, np.array([0.0, 0.1]), EvalGrid((16, 16, 16)))


def paper_field(method: str, overrides: dict, bounds_um) -> tuple:
    """(params, seeded field) of ``method``'s paper network with ``overrides``."""
    cls = default_registry().get("methods", method)
    instance = cls(cls.make_params("paper", overrides))
    p = instance.params
    return p, seeded_field(instance.encoding()[0], p.depth, p.width, bounds_um, p.seed)


def seconds_per_iteration(method: str, overrides: dict, problem: Problem, iterations: int,
                          rays: int = RAYS, samples: int = SAMPLES) -> float:
    """Median wall time of ``iterations`` training steps of ``method``'s paper network."""
    p, field = paper_field(method, {"rays": rays, "samples": samples, **overrides}, problem.eval_grid.bounds_um)
    data = TrainingData.from_problem(problem, torch.device("cpu"))
    field.set_output_level(float(data.targets.mean()))
    optimizer = make_optimizer(field, p.learning_rate)
    generator = torch.Generator().manual_seed(p.seed)
    return timings(lambda: training_step(field, optimizer, data, p.rays, p.samples, generator), iterations)[1]


def mlp_seconds(rays: int, samples: int, iterations: int) -> float:
    """Median wall time of forward + backward through the paper hash MLP alone (no encoding, no rendering):
    the part of an iteration that the encoding kernels cannot remove."""
    _, field = paper_field("hash", {"implementation": "fast"}, ((0, 1),) * 3)
    inputs = torch.rand(rays * samples, field.encoding.n_output_dims + 1)
    return timings(lambda: field.run_network(inputs).sum().backward(), iterations)[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--iterations", type=int, default=10, help="timed iterations per hash variant")
    parser.add_argument("--fourier-iterations", type=int, default=3, help="timed iterations of the 12 × 400 MLP")
    parser.add_argument("--rays", type=int, default=RAYS, help="rays per iteration (Table 3.1: 2048)")
    parser.add_argument("--samples", type=int, default=SAMPLES, help="samples per ray (Table 3.1: 64)")
    args = parser.parse_args()
    if min(args.iterations, args.fourier_iterations, args.rays, args.samples) < 1:
        parser.error("--iterations, --fourier-iterations, --rays and --samples must be ≥ 1")
    problem = timing_problem()
    size = {"rays": args.rays, "samples": args.samples}
    load_before = os.getloadavg()[0]
    rows = [
        ("hash reference (pure PyTorch)", seconds_per_iteration("hash", {"implementation": "reference"},
                                                                problem, args.iterations, **size)),
        ("hash fast (numba kernels)", seconds_per_iteration("hash", {"implementation": "fast"},
                                                            problem, args.iterations, **size)),
        ("fourier (12 × 400 MLP)", seconds_per_iteration("fourier", {}, problem, args.fourier_iterations, **size)),
    ]
    mlp_only = mlp_seconds(args.rays, args.samples, args.iterations)
    print(f"1-min load average {load_before:.2f} before, {os.getloadavg()[0]:.2f} after")
    print(f"{args.rays} rays × {args.samples} samples per iteration, paper networks, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, {os.cpu_count()} CPUs, {platform.processor() or platform.machine()}")
    for name, seconds in rows:
        print(f"  {name:32s} {seconds:8.3f} s/iteration   4000 iterations: {4000 * seconds / 60:7.1f} min")
    print(f"  {'hash MLP alone (fwd + bwd)':32s} {mlp_only:8.3f} s/iteration   (the floor of the fast path)")
    reference, fast, fourier = (s for _, s in rows)
    print(f"  reference / fast   = {reference / fast:6.2f}")
    print(f"  fourier / fast     = {fourier / fast:6.2f}")
    print(f"  fourier / reference = {fourier / reference:6.2f}")


if __name__ == "__main__":
    main()
