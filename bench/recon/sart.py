"""SART's update: simultaneous algebraic reconstruction, one view block at a time (plug-ins ``sart``, ``mte_sart``).

Per view block n (Andersen & Kak 1984)::

    x ← max(0, x + λ · A_nᵀ((b_n − A_n x) / A_n·1) / A_nᵀ·1)

Pixels that see no voxel (A_n·1 = 0), pixels held out to choose the
iteration (:mod:`bench.recon.classical`) and voxels the view does not see
(A_nᵀ·1 = 0) are left out. The per-view sensitivity A_nᵀ·1 is separable in
every slice (:meth:`ShiftAddProjector.view_sensitivity`), so it costs no
volume per view, and each view's step is fused with its back-projection
(:meth:`ShiftAddProjector.adjoint_view_step`: A_nᵀ(·) never goes to
memory). Start: a uniform volume carrying the measured total intensity (0
where no view looks).

References
----------
A. H. Andersen and A. C. Kak, "Simultaneous algebraic reconstruction technique
(SART)", Ultrasonic Imaging 6 (1984).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.recon.classical import ClassicalMethod, ClassicalParams, reciprocal, uniform_level
from bench.recon.projector import ShiftAddProjector


@dataclass(frozen=True)
class SARTParams(ClassicalParams):
    """SART settings; λ ∈ (0, 2) converges, λ = 1 with a few tens of sweeps is common."""

    iterations: int = 40
    """Most sweeps over all views per instant (the held-out pixels stop it earlier)."""
    relaxation: float = 1.0
    """SART step λ, in (0, 2)."""
    eval_every: int = 2
    """Hand the volumes to the engine for scoring every this many iterations."""


class SARTUpdate(ClassicalMethod):
    """SART's start and sweep; the plug-ins ``sart`` and ``mte_sart`` name it."""

    Params = SARTParams

    def start(self, projector: ShiftAddProjector, images: np.ndarray, keep: np.ndarray | None
              ) -> tuple[np.ndarray, dict]:
        seen = projector.ones_adjoint > 0
        volume = np.where(seen, uniform_level(projector, images, keep), 0).astype(np.float32)
        # A held-out pixel's residual is weighted 0 (its ray weight 1/(A_n·1) times keep).
        state = {
            "inv_ray_weight": [reciprocal(projector.view_ones_forward(n)) * (1 if keep is None else keep[n])
                               for n in range(projector.n_views)],
            "inv_sensitivity": [tuple(reciprocal(f) for f in projector.view_sensitivity(n))
                                for n in range(projector.n_views)],
        }
        return volume, state

    def iterate(self, projector: ShiftAddProjector, volume: np.ndarray, images: np.ndarray, state: dict) -> np.ndarray:
        lam = np.float32(self.params.relaxation)
        for n in range(projector.n_views):
            residual = (images[n] - projector.forward_view(volume, n)) * state["inv_ray_weight"][n]
            inv_rows, inv_cols = state["inv_sensitivity"][n]
            projector.adjoint_view_step(residual, n, volume, inv_rows, inv_cols, lam)
        return volume
