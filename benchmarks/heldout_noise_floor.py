"""A held-out-stopped method's held-out error against the noise floor of its held-out pixels (a diagnostic).

Behind docs/decisions.md, "Nor does a tolerance on the error above the noise floor":

    python benchmarks/heldout_noise_floor.py --method cgls --dataset poiseuille --imaging lab
    python benchmarks/heldout_noise_floor.py --method cgls --test-problem

and behind "Held-out pixels, not the discrepancy principle" (the D columns).

The held-out error is E² ≈ ν² + R²: ν the relative noise of the held-out pixels, R the error of the
prediction against the noise-free image. ν comes from two noise realisations of one quick dataset (the
camera seeds of repetitions 0 and 1, the calibration kept: ‖b₀ − b₁‖/√2 over the held-out pixels, relative
to ‖b₀‖ there) and from the images alone (:func:`bench.recon.holdout.heldout_noise_floor`, a
Poisson-Gaussian fit). ``--test-problem`` takes the unit tests' 30-photon Poisson problem
(tests/test_regularised.py) instead, whose clean images give ν exactly. Prints, per iteration, E averaged
over the instants and R = √(E² − ν²) averaged over them, for the exact ν (two realisations, clean images)
and the estimated one; and D, the kept pixels' residual over their own noise floor (the same ν over the
pixels the method fits), averaged over the instants: the discrepancy principle stops at the first D ≤ τ,
τ ≳ 1.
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
    """The held-out pixels ``method`` draws for every instant (its own rule, ``ClassicalMethod.fitting_data``);
    refuses a method that fits prepared images (MART's), whose noise is not the recorded pixels'."""
    images, held = method.fitting_data(problem, method.projector(problem))
    if not all(np.array_equal(b, raw) for b, raw in zip(images, problem.images)):
        raise SystemExit(f"{method.name} fits prepared images, not the recorded ones: their noise floor is not "
                         "the one this script estimates; use a method that fits the images as recorded")
    return held


def dataset_case(dataset: str, imaging: str, data: Path, method) -> tuple[object, list[np.ndarray]]:
    """The quick problem of repetition 0 and each instant's noise² per pixel, from two noise realisations."""
    plugin = default_registry().get("datasets", dataset)
    base = with_preset(plugin, {}, imaging)
    problems = []
    for repeat in (0, 1):
        overrides = {**base, **reseeded(plugin.make_params("quick", base), ("seed",), repeat)}
        path = ensure_dataset(dataset, root=data, overrides=overrides, profile="quick", progress=False)
        problems.append(load_problem(path, binning=PROBLEM_PROFILES["quick"]["binning"]))
    return problems[0], [np.square(b0.astype(np.float64) - b1) / 2
                         for b0, b1 in zip(problems[0].images, problems[1].images)]


def test_case() -> tuple[object, list[np.ndarray]]:
    """The 30-photon problem of tests/test_regularised.py and each instant's noise variance per pixel
    (Poisson: the clean mean)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    import test_regularised as t

    problem, truth = t._noisy_problem()
    clean = np.stack([t.PROJECTOR.forward(v) for v in truth])
    return problem, list(clean * (t.PHOTONS_PEAK / clean.max()))


def kept_residual(history, problem, held: list[np.ndarray]) -> np.ndarray:
    """(iterations, instants) ‖(b − A·x)_kept‖ / ‖b_kept‖, from the history's residual over all pixels and
    its held-out error: ‖r‖² = ‖r_kept‖² + ‖r_held‖²."""
    residual = history.pivot_table(index="iteration", columns="instant", values="residual").to_numpy()
    error = history.pivot_table(index="iteration", columns="instant", values="heldout_error").to_numpy()
    b2 = np.array([np.square(b.astype(np.float64)).sum() for b in problem.images])
    held2 = np.array([np.square(b.astype(np.float64))[m].sum() for b, m in zip(problem.images, held)])
    return np.sqrt(np.maximum(residual**2 * b2 - error**2 * held2, 0.0) / (b2 - held2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--method", default="cgls")
    parser.add_argument("--dataset", default="poiseuille")
    parser.add_argument("--imaging", default="lab")
    parser.add_argument("--data", default="data", type=Path, help="dataset folder (default data/)")
    parser.add_argument("--iterations", type=int, default=40)
    parser.add_argument("--test-problem", action="store_true", help="the unit tests' 30-photon problem")
    args = parser.parse_args()
    if args.method == "osem":  # its history's residual covers the first subset's views only (methods/osem.py)
        parser.error("--method osem: its residual covers one subset of views, so D cannot be formed; "
                     "use cgls, tv, sirt, sart or rld")
    threads.apply()
    cls = default_registry().get("methods", args.method)
    overrides = {"patience": args.iterations, "iterations": args.iterations}
    if args.test_problem:
        overrides["nz"] = 15  # tests/test_regularised.py: NZ
    method = cls(cls.make_params("quick", overrides))
    problem, noise = test_case() if args.test_problem else dataset_case(args.dataset, args.imaging, args.data,
                                                                        method)
    held = masks(problem, method)
    floors = {"exact": ([relative(n[m].sum(), b, m) for n, b, m in zip(noise, problem.images, held)],
                        [relative(n[~m].sum(), b, ~m) for n, b, m in zip(noise, problem.images, held)]),
              "estimated": ([heldout_noise_floor(b, m) for b, m in zip(problem.images, held)],
                            [heldout_noise_floor(b, ~m) for b, m in zip(problem.images, held)])}
    history = method.reconstruct(problem).history
    e = history.pivot_table(index="iteration", columns="instant", values="heldout_error")
    kept = kept_residual(history, problem, held)
    print(f"{args.method}, {'test problem' if args.test_problem else f'{args.dataset} {args.imaging}'}; ν per "
          f"instant: exact {np.round(floors['exact'][0], 4).tolist()}, "
          f"estimated {np.round(floors['estimated'][0], 4).tolist()}")
    r = {name: np.sqrt(np.maximum(e.to_numpy()**2 - np.square(held_floor), 0.0)).mean(axis=1)
         for name, (held_floor, _) in floors.items()}
    d = {name: (kept / np.array(kept_floor)).mean(axis=1) for name, (_, kept_floor) in floors.items()}
    print(f"{'iteration':>9} {'E':>7} {'R exact':>8} {'/ min':>6} {'R est.':>8} {'/ min':>6} {'D exact':>8} "
          f"{'D est.':>7}")
    for n, k in enumerate(e.index):
        print(f"{k:>9} {e.to_numpy()[n].mean():7.4f} {r['exact'][n]:8.4f} {r['exact'][n] / r['exact'].min():6.3f} "
              f"{r['estimated'][n]:8.4f} {r['estimated'][n] / r['estimated'].min():6.3f} {d['exact'][n]:8.3f} "
              f"{d['estimated'][n]:7.3f}")

if __name__ == "__main__":
    main()
