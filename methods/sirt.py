"""SIRT: simultaneous iterative reconstruction, all views at once, non-negative.

x ← max(0, x + λ·C·Aᵀ·R·(b − A·x)), R = 1/(A·1), C = 1/(Aᵀ·1) (Gilbert
1972): PyProximal's projected gradient (``ProximalGradient`` with a
``Box(lower=0)``) on z = C^-½·x for the operator R^½·A·C^½
(:func:`bench.recon.operator.sirt_scaled`). The fit uses the kept pixels;
the iteration count comes from the held-out ones (:mod:`bench.recon.holdout`).
Start: the uniform volume carrying the measured intensity. Per iteration one
forward and one back-projection; the frame's held-out prediction is the
forward the next gradient reuses.

References
----------
P. Gilbert, "Iterative methods for the three-dimensional reconstruction of an
object from projections", J. Theor. Biol. 36 (1972); J. Gregor and T. Benson,
IEEE Trans. Med. Imaging 27 (2008).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyproximal
from pyproximal.optimization.cls_primal import ProximalGradient

from bench.recon.classical import uniform_level
from bench.recon.operator import FIMicOperator, sirt_scaled
from bench.recon.projector import ShiftAddProjector
from bench.recon.regularised import HeldOutMethod, HeldOutParams


@dataclass(frozen=True)
class SIRTParams(HeldOutParams):
    """SIRT settings: λ ∈ (0, 2); held-out stopping usually ends it well before ``iterations``."""

    iterations: int = 200
    """Most iterations per instant."""
    eval_every: int = 5
    """Hand the volumes to the engine for scoring every this many iterations."""


class _SIRT:
    def __init__(self, projector: ShiftAddProjector, images: np.ndarray, weights: np.ndarray | None,
                 relaxation: float) -> None:
        self.op = FIMicOperator(projector, weights, reuse_last=True)
        scaled, self.col, row = sirt_scaled(self.op)
        data = row * (images if weights is None else images * weights)
        start = np.where(self.col > 0, uniform_level(projector, images), 0).astype(np.float32)
        z0 = np.divide(start, self.col, out=np.zeros_like(start), where=self.col > 0)
        self.solver = ProximalGradient()
        self.z, self.y = self.solver.setup(pyproximal.L2(Op=scaled, b=data.ravel()), pyproximal.Box(lower=0),
                                           x0=z0.ravel(), tau=relaxation)

    @property
    def volume(self) -> np.ndarray:
        return (self.col.ravel() * self.z).reshape(self.op.dims).astype(np.float32, copy=False)

    def step(self) -> None:
        self.z, self.y = self.solver.step(self.z, self.y)

    def projection(self) -> np.ndarray:
        self.op.matvec(self.volume.ravel())
        return self.op.last_projection


class SIRT(HeldOutMethod):
    name = "sirt"
    description = "SIRT (PyProximal projected gradient, R^½AC^½ scaling), held-out-pixel stopping"
    Params = SIRTParams
    profiles = {"quick": {"iterations": 60}, "paper": {}}

    def solver(self, projector, images, weights, candidate):
        return _SIRT(projector, images, weights, self.params.relaxation)
