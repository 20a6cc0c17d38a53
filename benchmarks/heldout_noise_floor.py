"""A held-out-stopped method's held-out error against the noise floor of its held-out pixels (a diagnostic).

Behind docs/decisions.md, "Nor does a tolerance on the error above the noise floor":

    python benchmarks/heldout_noise_floor.py --method cgls --dataset poiseuille --imaging lab
    python benchmarks/heldout_noise_floor.py --method cgls --test-problem

The held-out error is E² ≈ ν² + R²: ν the relative noise of the held-out pixels, R the error of the
prediction against the noise-free image. ν comes from two noise realisations of one quick dataset (the
camera seeds of repetitions 0 and 1, the calibration kept: ‖b₀ − b₁‖/√2 over the held-out pixels, relative
to ‖b₀‖ there) and from the images alone (:func:`bench.recon.holdout.heldout_noise_floor`, a
Poisson-Gaussian fit). ``--test-problem`` takes the unit tests' 30-photon Poisson problem
(tests/test_regularised.py) instead, whose clean images give ν exactly. Prints, per iteration, E averaged
over the instants and R = √(E² − ν²) averaged over them, for the exact ν (two realisations, clean images)
and the estimated one.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from bench.core import threads
from bench.core.registry import default_registry
from bench.recon.holdout import heldout_noise_floor
from bench.run.plan import PROBLEM_PROFILES
from bench.run.repetition import reseeded
from bench.simulation.presets import with_preset
from bench.store.datasets import ensure_dataset
from bench.store.loading import load_problem


def relative(noise_sq_sum: float, images: np.ndarray, mask: np.ndarray) -> float:
    """√(Σ noise²) / ‖b[mask]‖."""
    return math.sqrt(noise_sq_sum / np.square(images[mask].astype(np.float64)).sum())


def masks(problem, method) -> list[np.ndarray]:
    """The held-out pixels ``method`` draws for every instant (its own rule, ``ClassicalMethod.fitting_data``)."""
    return method.fitting_data(problem, method.projector(problem))[1]


def dataset_case(dataset: str, imaging: str, data: Path, method) -> tuple[object, list[float]]:
    """The quick problem of repetition 0 and each instant's exact ν, from two noise realisations."""
    plugin = default_registry().get("datasets", dataset)
    base = with_preset(plugin, {}, imaging)
    problems = []
    for repeat in (0, 1):
        overrides = {**base, **reseeded(plugin.make_params("quick", base), ("seed",), repeat)}
        path = ensure_dataset(dataset, root=data, overrides=overrides, profile="quick", progress=False)
        problems.append(load_problem(path, binning=PROBLEM_PROFILES["quick"]["binning"]))
    floors = [relative(np.square(b0.astype(np.float64) - b1).sum(where=m) / 2, b0, m)
              for b0, b1, m in zip(problems[0].images, problems[1].images, masks(problems[0], method))]
    return problems[0], floors


def test_case(method) -> tuple[object, list[float]]:
    """The 30-photon problem of tests/test_regularised.py and each instant's exact ν (Poisson: variance =
    clean mean)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    import test_regularised as t

    problem, truth = t._noisy_problem()
    clean = np.stack([t.PROJECTOR.forward(v) for v in truth])
    clean = clean * (t.PHOTONS_PEAK / clean.max())
    return problem, [relative(float(c[m].sum()), b, m) for c, b, m in zip(clean, problem.images,
                                                                           masks(problem, method))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--method", default="cgls")
    parser.add_argument("--dataset", default="poiseuille")
    parser.add_argument("--imaging", default="lab")
    parser.add_argument("--data", default="data", type=Path, help="dataset folder (default data/)")
    parser.add_argument("--iterations", type=int, default=40)
    parser.add_argument("--test-problem", action="store_true", help="the unit tests' 30-photon problem")
    args = parser.parse_args()
    threads.apply()
    cls = default_registry().get("methods", args.method)
    overrides = {"patience": args.iterations, "iterations": args.iterations}
    if args.test_problem:
        overrides["nz"] = 15  # tests/test_regularised.py: NZ
    method = cls(cls.make_params("quick", overrides))
    problem, exact = test_case(method) if args.test_problem else dataset_case(args.dataset, args.imaging,
                                                                               args.data, method)
    history = method.reconstruct(problem).history
    errors = history.pivot_table(index="iteration", columns="instant", values="heldout_error")
    estimated = [heldout_noise_floor(b, m) for b, m in zip(problem.images, masks(problem, method))]
    print(f"{args.method}, {'test problem' if args.test_problem else f'{args.dataset} {args.imaging}'}; ν per "
          f"instant: exact {np.round(exact, 4).tolist()}, estimated {np.round(estimated, 4).tolist()}")
    e = errors.to_numpy()
    r = {name: np.sqrt(np.maximum(e**2 - np.square(floors), 0.0)).mean(axis=1)
         for name, floors in (("exact", exact), ("estimated", estimated))}
    print(f"{'iteration':>9} {'E':>7} {'R exact':>8} {'/ min':>6} {'R est.':>8} {'/ min':>6}")
    for n, k in enumerate(errors.index):
        print(f"{k:>9} {e[n].mean():7.4f} {r['exact'][n]:8.4f} {r['exact'][n] / r['exact'].min():6.3f} "
              f"{r['estimated'][n]:8.4f} {r['estimated'][n] / r['estimated'].min():6.3f}")


if __name__ == "__main__":
    main()
