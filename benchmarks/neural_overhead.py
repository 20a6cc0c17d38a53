"""A quick hash training iteration against the MLP's own forward + backward for its batch, side by side.

A plain script for the docs (not part of the test suite)::

    .venv/bin/python benchmarks/neural_overhead.py [--iterations 150] [--profile]

On the quick Poiseuille dataset (``lab`` imaging, binning 4; built under
``data/`` if absent) it times, in one process and interleaved:

* ``train_field``'s loop with the hash method's quick recipe (768 rays × 24 samples,
  intensity ray sampling, occupancy depth sampling), its evaluations excluded: seconds per iteration;
* :func:`bench.neural.train.training_step` alone (sampling, rendering, loss, backward, Adam step);
* the MLP alone, forward + backward on 768 × 24 inputs: the floor no overhead removal goes below.

It prints the medians, their ratios and the 1-minute load average; ``--profile``
adds a cProfile of the training steps (the 15 most expensive calls).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import time
from pathlib import Path

import torch

from bench.core.registry import default_registry
from bench.core import threads
from bench.neural.field import seeded_field
from bench.neural.train import TrainingData, _proposal, make_optimizer, train_field, training_step
from bench.neural.sampling import RaySampler
from bench.run.plan import PROBLEM_PROFILES
from bench.simulation.presets import with_preset
from bench.store.datasets import ensure_dataset
from bench.store.loading import load_problem
from projector_timing import timings  # benchmarks/, the script's own folder


def quick_problem(data_root: Path):
    registry = default_registry()
    overrides = with_preset(registry.get("datasets", "poiseuille"), {}, "lab")
    path = ensure_dataset("poiseuille", root=data_root, overrides=overrides, profile="quick", progress=False)
    return load_problem(path, binning=PROBLEM_PROFILES["quick"]["binning"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--iterations", type=int, default=150, help="timed iterations of each measurement")
    parser.add_argument("--data", default="data", help="dataset folder (default data/)")
    parser.add_argument("--profile", action="store_true", help="also print a cProfile of the training steps")
    args = parser.parse_args()
    threads.apply()
    problem = quick_problem(Path(args.data))
    cls = default_registry().get("methods", "hash")
    method = cls(cls.make_params("quick", {"eval_every": 10**6, "iterations": args.iterations}))
    p = method.params
    make_encoding, implementation = method.encoding()
    load_before = os.getloadavg()[0]

    def field():
        return seeded_field(make_encoding, p.depth, p.width, problem.eval_grid.bounds_um, p.seed)

    tic = time.perf_counter()
    recon = train_field(problem, field(), p, method="hash", implementation=implementation, show_progress=False)
    loop_s = recon.info["train_s"] / recon.iterations
    loop_wall_s = (time.perf_counter() - tic) / recon.iterations

    net = field()
    data = TrainingData.from_problem(problem, torch.device("cpu"))
    optimizer = make_optimizer(net, p.learning_rate)
    generator = torch.Generator().manual_seed(0)
    sampler = RaySampler.by_intensity(data.targets, data.train_pixels, p.uniform_fraction)
    proposal = _proposal(problem, data, p, torch.device("cpu"))

    def step():
        training_step(net, optimizer, data, p.rays, p.samples, generator, sampler, proposal)

    step_s = timings(step, args.iterations)[1]
    inputs = torch.rand(p.rays * p.samples, net.encoding.n_output_dims + 1)
    mlp_s = timings(lambda: net.run_network(inputs).sum().backward(), args.iterations)[1]
    print(f"1-min load average {load_before:.2f} before, {os.getloadavg()[0]:.2f} after; torch "
          f"{torch.__version__}, {torch.get_num_threads()} threads, {threads.available_cores()} cores")
    print(f"quick hash ({p.rays} rays × {p.samples} samples, {p.ray_sampling} rays, {p.depth_sampling} depths), "
          f"medians over {args.iterations} iterations:")
    print(f"  train_field loop      {1e3 * loop_s:8.1f} ms/iteration  (wall incl. final grid: "
          f"{1e3 * loop_wall_s:.1f})")
    print(f"  training_step alone   {1e3 * step_s:8.1f} ms/iteration")
    print(f"  MLP fwd + bwd alone   {1e3 * mlp_s:8.1f} ms/iteration")
    print(f"  loop / MLP = {loop_s / mlp_s:.2f}   step / MLP = {step_s / mlp_s:.2f}")
    if args.profile:
        profiler = cProfile.Profile()
        profiler.enable()
        for _ in range(args.iterations):
            step()
        profiler.disable()
        pstats.Stats(profiler).sort_stats("tottime").print_stats(15)


if __name__ == "__main__":
    main()
