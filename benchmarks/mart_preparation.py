"""MART on prepared images at paper size: the first sweeps' truth scores per image preparation.

A diagnostic (it scores with the truth), behind docs/decisions.md, "MART at full resolution":

    python benchmarks/mart_preparation.py data/<paper poiseuille entry> plain,g1+t2,g3 3

Each variant is '+'-joined options: ``g<σ>`` Gaussian smoothing σ (binned px, binning 1 here), ``t<k>``
the level + k robust σ taken off and clipped, ``r<μ>`` MART's exponent, ``n`` the ratio guard ε set to the
images' robust σ; ``plain`` the images as recorded. No held-out pixels: every sweep is scored.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import median_abs_deviation

from bench.core.registry import discover
from bench.recon.classical import resample
from bench.recon.image_preparation import tomo_piv_prepared
from bench.scoring.evaluation import Evaluator
from bench.store.loading import load_case

SCORED_SWEEPS = (1, 2, 3, 5, 8, 12, 20)


def main(entry: str, variants: str, sweeps: int) -> None:
    problem, truth = load_case(Path(entry), binning=1)
    registry = discover()
    mart = registry.get("methods", "mart")
    metrics = [registry.get("metrics", m)() for m in ("beamlet_mask", "velocity")]
    evaluator = Evaluator(metrics, problem, truth)
    for variant in variants.split(","):
        options = dict((t[0], float(t[1:] or 1)) for t in variant.split("+") if t != "plain")
        method = mart(mart.make_params("paper", {"relaxation": options.get("r", 1.0), "smoothing_px": 0.0,
                                                 "threshold_sigma": None}))
        projector = method.projector(problem)
        tic = time.perf_counter()
        images, volumes, states = [], [], []
        for recorded in problem.images:
            prepared = tomo_piv_prepared(recorded, None, options.get("g", 0.0), options.get("t"))
            volume, state = method.start(projector, prepared, None)
            if "n" in options:
                state["eps"] = np.float32(median_abs_deviation(prepared, axis=None, scale="normal"))
            images.append(prepared), volumes.append(volume), states.append(state)
        for sweep in range(1, sweeps + 1):
            volumes = [method.iterate(projector, v, b, s) for v, b, s in zip(volumes, images, states)]
            if sweep in SCORED_SWEEPS or sweep == sweeps:
                stack = np.stack([resample(v, projector.grid, problem.eval_grid) for v in volumes])
                scores = evaluator.score(stack).per_instant
                print(f"{variant:12s} sweep {sweep:2d}  mask NRMSE {max(r['mask_nrmse'] for r in scores):.4f}  "
                      f"velocity {scores[0]['velocity_rms_pct']:.2f} % u_max  "
                      f"({time.perf_counter() - tic:.0f} s)", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
