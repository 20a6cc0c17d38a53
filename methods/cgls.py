"""CGLS: conjugate gradients on the normal equations AᵀW·A·x = AᵀW·b, stopped by held-out pixels.

PyLops' ``CGLS`` (Hestenes & Stiefel 1952; Björck 1996) on the kept pixels
(W = 0 on the held-out ones), started from x = 0. CGLS is unconstrained
(voxels may go negative) and semi-convergent: it fits the large singular
values first and the noise last, so the iteration count is its
regularisation, chosen by the held-out error (:mod:`bench.recon.holdout`).
Per iteration one forward and one back-projection; the held-out prediction
A·x is carried along, A·x ← A·x + α·A·c, from the projection A·c of the
search direction the solver computes anyway.

References
----------
Å. Björck, *Numerical Methods for Least Squares Problems*, SIAM (1996), §7.4.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pylops.optimization.cls_basic import CGLS as PyLopsCGLS

from bench.recon.operator import FIMicOperator
from bench.recon.projector import ShiftAddProjector
from bench.recon.regularised import HeldOutMethod, HeldOutParams


@dataclass(frozen=True)
class CGLSParams(HeldOutParams):
    """CGLS settings; ``relaxation`` is unused (CGLS takes its own steps)."""

    iterations: int = 100
    """Most iterations per instant."""
    eval_every: int = 2
    """Hand the volumes to the engine for scoring every this many iterations."""


class _CGLS:
    def __init__(self, projector: ShiftAddProjector, images: np.ndarray, weights: np.ndarray | None) -> None:
        self.op = FIMicOperator(projector, weights)
        data = images if weights is None else images * weights
        self.solver = PyLopsCGLS(self.op)
        self.x = self.solver.setup(data.ravel(), niter=None, tol=0.0)
        self._projection = np.zeros(projector.image_shape, dtype=np.float32)

    @property
    def volume(self) -> np.ndarray:
        return self.x.reshape(self.op.dims)

    def step(self) -> None:
        q = self.solver.q
        alpha = self.solver.kold / float(q.dot(q))  # the step CGLS takes along c (no damping)
        self._projection += np.float32(alpha) * self.op.last_projection  # A·c, from the solver's own matvec
        self.x = self.solver.step(self.x)

    def projection(self) -> np.ndarray:
        return self._projection


class CGLS(HeldOutMethod):
    name = "cgls"
    description = "CGLS (PyLops) from zero, unconstrained, held-out-pixel stopping"
    Params = CGLSParams
    profiles = {"quick": {"iterations": 40}, "paper": {}}

    def solver(self, projector, images, weights, candidate):
        return _CGLS(projector, images, weights)
