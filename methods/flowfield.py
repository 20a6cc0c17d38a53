"""Joint scalar-and-motion neural field: E(x, t_k) = s_k · E₀(x − d_k(x)) (issue 20, part 1).

One hash-encoded scalar field E₀ at t₀ and one smooth backward displacement
d_k per later instant (:mod:`bench.neural.motion`: trilinear on a coarse
control grid, ``motion_shape`` nodes (z, y, x) spanning the box) explain
every image of every instant; s_k is a learned per-instant signal ratio
(bleaching decay), s₀ = 1, d₀ = 0. Diffusion is not modelled.

Two stages, both :func:`bench.neural.train.train_field` with its truth-free
stopping rule (held-out pixels, ``holdout_patience``, best weights restored):

1. ``scalar_iterations`` of a hash field (the ``hash`` method's) for each
   instant alone, on that instant's images. Their volumes start the motion:
   per z-node the cross-correlation of the two instants' z-slab means, a
   node with a weak peak or an outlier among its neighbours interpolated
   from the others (:func:`bench.neural.motion.slab_shifts`; ``motion_init = "zero"`` starts
   from d = 0 instead), and instant 0's field starts E₀.
2. ``iterations`` of the warped field, E₀, d_k and s_k together, at
   ``joint_learning_rate``; the motion moves by about
   ``joint_learning_rate · motion_unit_um`` µm per step; ``bending`` weighs a
   second-difference penalty on the control values. The motion is not
   constrained to be divergence-free.

The returned volumes are the warped field on the eval grid;
``displacement_um`` the forward pair displacements on a grid of at most
``DISPLACEMENT_SIDE`` voxels per axis over the same box
(:func:`bench.neural.motion.forward_displacements`; its residual in
``info["inversion_residual_um"]``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import pandas as pd
import torch

from bench.core.errors import ParameterError
from bench.core.problem import EvalGrid, Problem, Reconstruction
from bench.neural.field import seeded_field
from bench.core.plugins import Method, MonitorCallback
from bench.neural.hash_encoding import make_hash_encoding, resolve_implementation
from bench.neural.method import HASH_QUICK_PROFILE, HashParams
from bench.neural.motion import MotionGrid, WarpedField, forward_displacements, slab_shifts
from bench.neural.train import normalised_times, train_field

DISPLACEMENT_SIDE = 64  # most voxels per axis of the returned displacement grid


@dataclass(frozen=True)
class FlowFieldParams(HashParams):
    """The hash field's settings (stage 1) plus the motion and the joint stage (``iterations``)."""

    scalar_iterations: int = 2000  # stage 1: iterations of each instant's own hash field (start E₀ and the motion)
    iterations: int = 2000  # stage 2: E₀, motion and signal ratios together
    joint_learning_rate: float = 3e-3  # stage 2's Adam rate (the hash tables arrive trained)
    motion_shape: tuple[int, ...] = (17, 5, 5)  # control nodes (z, y, x) spanning the box
    motion_unit_um: float = 100.0  # the control values' unit: about joint_learning_rate · this µm per step
    bending: float = 0.0  # weight of the control values' mean squared second difference (unit²)
    motion_init: str = "correlation"  # "correlation" (z-slab means of stage 1's volumes) or "zero"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.scalar_iterations < 1:
            raise ParameterError(f"scalar_iterations must be ≥ 1, not {self.scalar_iterations}")
        if not self.joint_learning_rate > 0:
            raise ParameterError(f"joint_learning_rate must be > 0, not {self.joint_learning_rate}")
        if len(self.motion_shape) != 3 or min(self.motion_shape) < 2:
            raise ParameterError(f"motion_shape is 3 node counts (z, y, x), each ≥ 2; not {self.motion_shape}")
        if not self.motion_unit_um > 0 or self.bending < 0:
            raise ParameterError(f"motion_unit_um must be > 0 and bending ≥ 0, not {self.motion_unit_um} and "
                                 f"{self.bending}")
        if self.motion_init not in ("correlation", "zero"):
            raise ParameterError(f"motion_init must be 'correlation' or 'zero', not {self.motion_init!r}")


class FlowField(Method):
    name = "flowfield"
    description = "Joint neural scalar field and smooth displacement per instant, E = s·E₀(x − d(x)) (issue 20)"
    Params = FlowFieldParams
    profiles = {
        # the hash quick profile's sampling; 300 iterations per instant alone, 600 joint (docs/neural.md, flowfield)
        "quick": {"scalar_iterations": 300, "iterations": 600, **HASH_QUICK_PROFILE},
        "paper": {},
    }

    def reconstruct(self, problem: Problem, *, progress: Callable[[int, int], None] | None = None,
                    monitor: MonitorCallback | None = None) -> Reconstruction:
        """Stage 1 (one hash field per instant), the motion's start, stage 2 (the warped field); see the module
        docstring."""
        if problem.n_instants < 2:
            raise ParameterError("flowfield needs at least two instants (it reconstructs their motion)")
        p = self.params
        implementation = resolve_implementation(p.implementation, p.device)
        total = problem.n_instants * p.scalar_iterations + p.iterations

        def make_encoding():
            return make_hash_encoding(p.layout(), implementation, p.seed)

        fits = []
        for instant in range(problem.n_instants):  # stage 1: each instant alone, one hash field each
            alone = Problem(problem.dataset, problem.geometry, problem.images[instant : instant + 1],
                            problem.times_s[instant : instant + 1], problem.eval_grid, problem.meta)
            field = seeded_field(make_encoding, p.depth, p.width, problem.eval_grid.bounds_um, p.seed + instant)
            done = sum(f.iterations for _, f in fits)
            fit = train_field(alone, field, dataclasses.replace(p, iterations=p.scalar_iterations),
                              method=f"{self.name}-instant{instant}", implementation=implementation,
                              progress=_offset_progress(progress, done, total), show_progress=progress is None)
            fits.append((field, fit))
        offset = sum(f.iterations for _, f in fits)
        scalar, first_volumes = fits[0][0], np.concatenate([f.volumes for _, f in fits])
        motion = MotionGrid(problem.n_instants - 1, tuple(p.motion_shape), problem.eval_grid.bounds_um,
                            p.motion_unit_um, p.bending)
        start_um, replaced = self.starting_motion(first_volumes, problem.eval_grid)
        motion.set_um(start_um)
        times = torch.tensor(normalised_times(problem.times_s), dtype=torch.float32)
        # E₀ was fitted to instant 0's images over their own maximum; the joint fit divides by the maximum of all
        level = fits[0][1].info["image_scale"] / float(np.asarray(problem.images).max())
        warped = WarpedField(scalar, motion, times, level)
        joint_params = dataclasses.replace(p, learning_rate=p.joint_learning_rate)
        second = train_field(problem, warped, joint_params, method=self.name, implementation=implementation,
                             progress=_offset_progress(progress, offset, total),
                             monitor=None if monitor is None else lambda i, v: monitor(offset + i, v),
                             show_progress=progress is None)
        grid = EvalGrid(tuple(min(n, DISPLACEMENT_SIDE) for n in problem.eval_grid.shape), problem.eval_grid.bounds_um)
        warped.to("cpu")
        displacement, residual = forward_displacements(motion, grid)
        info = {**second.info, "scalar_stage": [_prefixed(f.info) for _, f in fits],
                "signal_ratios": [float(s) for s in warped.ratios.detach()],
                "starting_motion_um": start_um[:, :2, :, 0, 0].tolist(),
                "starting_motion_replaced_nodes": replaced.sum(axis=1).tolist(),
                "inversion_residual_um": residual, "displacement_grid": list(grid.shape)}
        info["train_s"] = sum(f.info["train_s"] for _, f in fits) + second.info["train_s"]
        info["eval_s"] = sum(f.info["eval_s"] for _, f in fits) + second.info["eval_s"]
        return Reconstruction(volumes=second.volumes, history=_joined([f for _, f in fits], second),
                              iterations=offset + second.iterations, device=second.device, info=info,
                              displacement_um=displacement)

    def starting_motion(self, volumes: np.ndarray, grid: EvalGrid) -> tuple[np.ndarray, np.ndarray]:
        """Control values (n_instants − 1, 3, gz, gy, gx) µm from stage 1's volumes (slab shifts, dz = 0) and
        the z-nodes whose slab shift was replaced (bool, n_instants − 1 × gz)."""
        gz, gy, gx = self.params.motion_shape
        start = np.zeros((len(volumes) - 1, 3, gz, gy, gx))
        replaced = np.zeros((len(volumes) - 1, gz), dtype=bool)
        if self.params.motion_init == "correlation":
            for k in range(1, len(volumes)):
                shifts, replaced[k - 1] = slab_shifts(volumes[0], volumes[k], grid, gz)
                start[k - 1, :2] = shifts.T[:, :, None, None]
        return start, replaced


def _offset_progress(progress: Callable[[int, int], None] | None, offset: int, total: int
                     ) -> Callable[[int, int], None] | None:
    return None if progress is None else lambda done, _: progress(offset + done, total)


def _prefixed(info: dict[str, Any]) -> dict[str, Any]:
    keep = ("train_s", "eval_s", "best_iteration", "stopped", "seconds_per_iteration", "n_parameters")
    return {k: info[k] for k in keep if k in info}


def _joined(fits: list[Reconstruction], joint: Reconstruction) -> pd.DataFrame:
    """Every stage's history, iterations and training time counted on across the stages (stage 1 in instant
    order, then the joint stage)."""
    parts, iterations, seconds = [], 0, 0.0
    for instant, fit in enumerate(fits):
        parts.append(fit.history.assign(instant=instant, iteration=fit.history["iteration"] + iterations,
                                        wall_s=fit.history["wall_s"] + seconds, stage="scalar"))
        iterations, seconds = iterations + fit.iterations, seconds + fit.info["train_s"]
    parts.append(joint.history.assign(iteration=joint.history["iteration"] + iterations,
                                      wall_s=joint.history["wall_s"] + seconds, stage="joint"))
    return pd.concat(parts, ignore_index=True)
