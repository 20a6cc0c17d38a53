"""The FIMic projector as a PyLops linear operator (docs/decisions.md, "Regularised solvers on PyLops").

:class:`FIMicOperator` wraps a :class:`bench.recon.projector.ShiftAddProjector`
(its PSF included) as ``pylops.LinearOperator`` A_W = W·A from flat volumes
(nz·ny·nx voxels) to flat EIs (n_views·h·w px), so the solvers of PyLops and
PyProximal (CGLS, LSQR, primal–dual, proximal gradient) run on our numba
kernels unchanged. The optional pixel weights W (≥ 0, e.g. 0 on the held-out
pixels of :mod:`bench.recon.holdout`) multiply the projections and the
back-projected images alike, so the adjoint stays the exact transpose
(``pylops.utils.dottest`` checks it in tests/test_regularised.py).

Every forward call keeps the unweighted projection A·x of its input in
:attr:`FIMicOperator.last_projection` (all pixels, held-out ones included),
so a method can score its held-out pixels from the projection its solver
already computed instead of projecting again; with ``reuse_last=True`` a
forward call on a volume equal to the previous one returns that projection
(a solver that projects the iterate the method just scored pays once).
"""

from __future__ import annotations

import numpy as np
import pylops

from bench.core.errors import ParameterError
from bench.recon.classical import reciprocal
from bench.recon.projector import ShiftAddProjector


class FIMicOperator(pylops.LinearOperator):
    """W·A of a projector as a float32 PyLops operator (dims: the volume, dimsd: the EIs)."""

    def __init__(self, projector: ShiftAddProjector, weights: np.ndarray | None = None, *,
                 reuse_last: bool = False) -> None:
        if weights is not None:
            weights = np.ascontiguousarray(weights, dtype=np.float32)
            if weights.shape != projector.image_shape or not (np.isfinite(weights).all() and (weights >= 0).all()):
                raise ParameterError(f"pixel weights must be finite, ≥ 0 and of shape {projector.image_shape}")
        self.projector = projector
        self.weights = weights
        self.last_projection: np.ndarray | None = None
        self._last_input: np.ndarray | None = np.empty(0, dtype=np.float32) if reuse_last else None
        super().__init__(dtype=np.dtype(np.float32), dims=projector.shape, dimsd=projector.image_shape,
                         name="FIMic")

    def _matvec(self, x: np.ndarray) -> np.ndarray:
        volume = np.asarray(x, dtype=np.float32).reshape(self.dims)
        if self._last_input is not None and np.array_equal(volume, self._last_input):
            images = self.last_projection
        else:
            images = self.projector.forward(volume)
            if self._last_input is not None:
                self._last_input = volume.copy()
        self.last_projection = images
        return (images if self.weights is None else images * self.weights).ravel()

    def _rmatvec(self, y: np.ndarray) -> np.ndarray:
        images = np.asarray(y, dtype=np.float32).reshape(self.dimsd)
        if self.weights is not None:
            images = images * self.weights
        return self.projector.adjoint(images, out=np.empty(self.dims, dtype=np.float32)).ravel()


def ray_sums(operator: FIMicOperator) -> tuple[np.ndarray, np.ndarray]:
    """(A_W·1 per pixel, A_Wᵀ·W·1 per voxel): the ray sums and the sensitivities of the weighted operator."""
    projector, weights = operator.projector, operator.weights
    if weights is None:
        return projector.ones_forward, projector.ones_adjoint
    return projector.ones_forward * weights, projector.adjoint(weights)


def sirt_scaled(operator: FIMicOperator) -> tuple[pylops.LinearOperator, np.ndarray, np.ndarray]:
    """B = R^½·A_W·C^½ with R = 1/(A_W·1) per pixel and C = 1/(A_Wᵀ·1) per voxel (0 where unseen).

    Returns (B, C^½ as a volume, R^½ as images). ‖B‖ ≤ 1 (Schur), so a step of 1
    is safe; gradient steps on z with x = C^½·z are SIRT's (Gregor & Benson
    2008), and the data term ½‖R^½(A_W·x − W·b)‖² is SIRT's weighted fit.
    """
    rays, sensitivity = ray_sums(operator)
    row = np.sqrt(reciprocal(rays))
    col = np.sqrt(reciprocal(sensitivity))
    scaled = pylops.Diagonal(row.ravel(), dtype="float32") @ operator @ pylops.Diagonal(col.ravel(), dtype="float32")
    return scaled, col, row
