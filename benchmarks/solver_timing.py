"""Seconds per iteration of TV, CGLS, OSEM and SIRT (PyLops/PyProximal) beside SART's and RLD's, in one process.

A plain script for the closing notes and docs (not part of the test suite)::

    nice -n 19 .venv/bin/python benchmarks/solver_timing.py [--binning 4] [--iterations 3] [--methods ...]

``--binning 1`` is paper size (454² EIs, 454² × 532 voxels, 19 views),
``--binning 4`` the quick size. The images are the projections of the 3 × 2
beamlets of benchmarks/projector_timing.py with 7 % of the pixels held out
(weight 0), as the methods run them. Per method: the setup time, the median
seconds per iteration over ``--iterations`` iterations after one warm-up
iteration (each iteration is the solver's step and the held-out prediction
the frame asks for), the forward and adjoint projector calls per iteration
(counted, in units of all 19 views: OSEM's subsets add up to one), and the
library's share, the iteration less the time of those projector calls
(one forward and one adjoint of all views, timed here). The 1-minute load
average is printed before and after.
"""

from __future__ import annotations

import argparse
import inspect
import time

import numpy as np
import pandas as pd

from bench.core.geometry import FIMicGeometry
from bench.core.registry import default_registry
from bench.core.resources import load_average
from bench.recon.classical import isotropic_nz
from bench.recon.holdout import holdout_mask
from bench.recon.projector import ShiftAddProjector
from projector_timing import beamlet_volume  # benchmarks/, the script's own folder

HELD_OUT = ("tv", "cgls", "osem", "sirt")


CALLS = {"forward": ("forward", 1), "forward_view": ("forward", 0), "adjoint": ("adjoint", 1),
         "adjoint_view": ("adjoint", 0), "adjoint_view_step": ("adjoint", 0)}
"""Projector entry points: (kind, 1 if the call covers all the projector's views else 0: one view)."""


class _Counter:
    """Counts forward and adjoint calls of every ShiftAddProjector, weighted by each call's share of the views."""

    def __init__(self, n_views: int) -> None:
        self.n_views, self.calls = n_views, {"forward": 0.0, "adjoint": 0.0}
        for attribute, (kind, whole) in CALLS.items():
            original = getattr(ShiftAddProjector, attribute)

            def counted(projector, *args, _original=original, _kind=kind, _whole=whole, **kwargs):
                self.calls[_kind] += (projector.n_views if _whole else 1) / self.n_views
                return _original(projector, *args, **kwargs)

            setattr(ShiftAddProjector, attribute, counted)

    def reset(self) -> None:
        self.calls = dict.fromkeys(self.calls, 0.0)


def _median_step(step, iterations: int) -> float:
    step()  # warm-up: numba compilation, caches
    times = []
    for _ in range(iterations):
        tic = time.perf_counter()
        step()
        times.append(time.perf_counter() - tic)
    return float(np.median(times))


def rows(binning: int, iterations: int, methods: list[str]) -> list[dict]:
    geometry = FIMicGeometry.default().binned(binning)
    projector = ShiftAddProjector(geometry, isotropic_nz(geometry))
    volume = beamlet_volume(projector)
    images = projector.forward(volume)
    weights = (~holdout_mask(images, 0.07, 0)).astype(np.float32)
    projector_s = _median_step(lambda: projector.adjoint(projector.forward(volume)), iterations)
    counter = _Counter(projector.n_views)
    registry = default_registry()
    out = []
    for name in methods:
        cls = registry.get("methods", name)
        method = cls(cls.make_params("paper"))
        counter.reset()
        tic = time.perf_counter()
        if name in HELD_OUT:
            solver = method.solver(projector, images, weights, method.candidates()[0])
            solver.projection()

            def step(solver=solver):
                solver.step()
                solver.projection()
        else:
            # The classical frame's start takes the kept pixels where it has held-out stopping.
            keep = (weights,) if "keep" in inspect.signature(method.start).parameters else ()
            state_volume, state = method.start(projector, images, *keep)

            def step(method=method, state_volume=state_volume, state=state):
                method.iterate(projector, state_volume, images, state)
        setup_s = time.perf_counter() - tic
        counter.reset()
        seconds = _median_step(step, iterations)
        calls = {k: v / (iterations + 1) for k, v in counter.calls.items()}
        out.append({"method": name, "setup s": setup_s, "s / iteration": seconds,
                    "forward / it": calls["forward"], "adjoint / it": calls["adjoint"],
                    "library s / it": (seconds - projector_s) if name in HELD_OUT else float("nan")})
        del step
    out.append({"method": "forward + adjoint", "setup s": 0.0, "s / iteration": projector_s,
                "forward / it": 1.0, "adjoint / it": 1.0, "library s / it": float("nan")})
    for row in out:
        row["volume (z×y×x)"] = "×".join(map(str, projector.shape))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--binning", type=int, default=4, choices=(1, 2, 4, 8))
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--methods", default="sart,rld,tv,cgls,osem,sirt")
    args = parser.parse_args()
    before = load_average()
    table = pd.DataFrame(rows(args.binning, args.iterations, args.methods.split(",")))
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    print(f"binning {args.binning}, median of {args.iterations} iterations after a warm-up; "
          f"1-minute load average {before:.2f} before, {load_average():.2f} after")


if __name__ == "__main__":
    main()
