"""``python -m bench timeit METHOD``: a method's time per iteration, N times, with its spread and the load.

One timing is a whole reconstruction of K iterations (``iterations=K``, the
method's start and its final volumes included, no scoring) of a quick
dataset, divided by K (a larger K dilutes the start); it is
repeated N times after one untimed warm-up reconstruction (compiles the
kernels, fills the caches). The median is the figure to quote, the spread
(IQR, min–max) says how far to trust it, and the load average before and
after says what else ran: above the core count the timings are doubtful
(docs/benchmarking.md, "Timings you can trust"). A method without an
``iterations`` parameter (the baselines) is timed per reconstruction.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.core.errors import BenchError
from bench.core.plugins import Method
from bench.core.problem import Problem
from bench.core.resources import ResourceMeter


@dataclass(frozen=True)
class Timing:
    """Seconds per iteration of ``repeat`` reconstructions (wall and CPU), with the conditions they ran under."""

    method: str
    iterations: int
    """Iterations per reconstruction (1 for a method without iterations)."""
    per: str
    """What one figure covers: ``iteration`` or ``reconstruction`` (a method without iterations)."""
    wall_s: tuple[float, ...]
    """Wall time per iteration of each repeat, s."""
    cpu_s: tuple[float, ...]
    """Process CPU time (all threads) per iteration of each repeat, s."""
    load_before: float
    """Largest 1-minute load average at the start of a repeat."""
    load_after: float
    """Largest 1-minute load average at the end of a repeat."""
    threading_layer: str
    threads: int
    cores: int
    """CPUs this process may run on."""

    @property
    def busy(self) -> bool:
        """Whether the machine ran more than it has cores at some point (the timings are doubtful)."""
        return max(self.load_before, self.load_after) > self.cores

    def summary(self) -> dict[str, float]:
        """Median, quartiles, min and max of the wall time per iteration and the median CPU time, s."""
        wall = np.asarray(self.wall_s)
        q1, median, q3 = np.percentile(wall, [25, 50, 75])
        return {"median_s": float(median), "q1_s": float(q1), "q3_s": float(q3), "min_s": float(wall.min()),
                "max_s": float(wall.max()), "cpu_median_s": float(np.median(self.cpu_s))}

    def text(self, what: str) -> str:
        """The lines ``timeit`` prints."""
        s = self.summary()
        lines = [
            f"{self.method} on {what}: {len(self.wall_s)} repeats of {self.iterations} iteration(s)",
            f"per {self.per}: median {s['median_s']:.4g} s, IQR {s['q1_s']:.4g}-{s['q3_s']:.4g} s, "
            f"min {s['min_s']:.4g} s, max {s['max_s']:.4g} s (wall); median CPU {s['cpu_median_s']:.4g} s",
            f"load average {self.load_before:.2f} before, {self.load_after:.2f} after ({self.cores} cores); "
            f"numba threading layer {self.threading_layer}, {self.threads} threads",
        ]
        if self.busy:
            lines.append(f"warning: the load exceeded the {self.cores} cores; these timings are doubtful")
        return "\n".join(lines)


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def check_counts(repeat: int, iterations: int) -> None:
    """Refuse a repeat or iteration count below 1."""
    for name, value in (("--repeat", repeat), ("--iterations", iterations)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise BenchError(f"{name} must be an integer ≥ 1, not {value!r}")


def method_params(cls: type[Method], profile: str, iterations: int) -> tuple[Any, int, str]:
    """``cls``'s parameters of ``profile`` with ``iterations`` set where it has them.

    Returns (params, iterations per reconstruction, what one figure covers:
    ``iteration``, or ``reconstruction`` for a method without iterations).
    """
    fields = {f.name for f in dataclasses.fields(cls.Params)}
    if "iterations" not in fields:
        return cls.make_params(profile), 1, "reconstruction"
    overrides: dict[str, Any] = {"iterations": iterations}
    if "eval_every" in fields:
        overrides["eval_every"] = iterations  # no iterate is handed out for scoring but the last
    return cls.make_params(profile, overrides), iterations, "iteration"


def _quiet(done: int, total: int) -> None:
    """A progress callback that shows nothing (no bar in the timed loop)."""


def time_method(cls: type[Method], params: Any, problem: Problem, *, repeat: int, iterations: int,
                per: str = "iteration") -> Timing:
    """Time ``repeat`` reconstructions of ``problem`` by ``cls(params)`` (``iterations`` each) after one warm-up."""
    check_counts(repeat, iterations)
    cls(params).reconstruct(problem, progress=_quiet)  # warm-up: compiled kernels, caches
    meters = []
    for _ in range(repeat):
        with ResourceMeter() as meter:
            cls(params).reconstruct(problem, progress=_quiet)
        meters.append(meter)
    return Timing(cls.name, iterations, per, tuple(m.wall_s / iterations for m in meters),
                  tuple(m.cpu_s / iterations for m in meters), max(m.load_before for m in meters),
                  max(m.load_after for m in meters), meter.threading_layer, meter.threads, _cores())


def cli_timeit(args: argparse.Namespace) -> int:
    """``python -m bench timeit``: check the request, load the quick dataset, time, print."""
    from bench.store.datasets import ensure_dataset
    from bench.store.loading import load_problem
    from bench.simulation.presets import with_preset
    from bench.core.registry import default_registry
    from bench.run.plan import PROBLEM_PROFILES

    check_counts(args.repeat, args.iterations)
    registry = default_registry()
    cls = registry.get("methods", args.method)
    synthetic = registry.plugins["datasets"].get(args.dataset)  # None: a recording imported under --data
    overrides = with_preset(synthetic, {}, args.imaging) if synthetic is not None else {}
    params, iterations, per = method_params(cls, args.profile, args.iterations)
    binning = PROBLEM_PROFILES[args.profile]["binning"]
    path = ensure_dataset(args.dataset, root=Path(args.data), overrides=overrides, profile=args.profile,
                          progress=not args.quiet)
    problem = load_problem(path, binning=binning)
    timing = time_method(cls, params, problem, repeat=args.repeat, iterations=iterations, per=per)
    imaging = overrides.get("preset", "default") if synthetic is not None else "recorded"
    print(timing.text(f"{args.dataset} ({args.profile} profile, {imaging} imaging, "
                      f"binning {binning}, {problem.n_instants} instants, {len(problem.geometry.view_numbers)} views)"))
    return 0
