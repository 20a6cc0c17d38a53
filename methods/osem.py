"""OSEM: ordered-subset Richardson–Lucy (ML-EM), the views split into subsets, stopped by held-out pixels.

One iteration visits every subset S of views once (Hudson & Larkin 1994)::

    x ← x · A_Sᵀ(W·b_S / A_S·x) / A_Sᵀ(W·1)

with W = 0 on the held-out pixels; subset s holds the views s, s + n, s + 2n,
… of ``geometry.used_views`` (n = ``subsets``), so each subset spans the
whole angular range. Every subset is a :class:`bench.recon.operator.FIMicOperator`
of its views; PyLops and PyProximal have no EM solver, so the update is
written here with the engine's :func:`bench.recon.classical.multiplicative_update`.
One iteration costs one forward and one back-projection of every view. The
first subset's forward is taken at the end of a sweep, not the start of the
next: it is then A_S₀·x of the finished iterate, so the held-out error is
scored exactly on the first subset's views (``scored_views``, a quarter of
the views with 4 subsets, spread over the whole angular range) at no extra
projection. The other subsets' projections belong to partly updated volumes
and are not scored. Start: the uniform volume carrying the measured
intensity; ``subsets = 1`` is plain RLD.

References
----------
H. M. Hudson and R. S. Larkin, "Accelerated image reconstruction using
ordered subsets of projection data", IEEE Trans. Med. Imaging 13 (1994).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.core.errors import ParameterError
from bench.recon.classical import multiplicative_update, reciprocal, uniform_level
from bench.recon.operator import FIMicOperator
from bench.recon.projector import ShiftAddProjector
from bench.recon.regularised import HeldOutMethod, HeldOutParams


@dataclass(frozen=True)
class OSEMParams(HeldOutParams):
    """OSEM settings; with n subsets one iteration is worth about n RLD iterations."""

    iterations: int = 30
    """Most sweeps over all subsets per instant."""
    subsets: int = 4
    """Subsets of views (≥ 1; with fewer views than subsets, one subset per view)."""
    eval_every: int = 1
    """Hand the volumes to the engine for scoring every this many iterations."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.subsets < 1:
            raise ParameterError(f"subsets must be ≥ 1, not {self.subsets}")


class _OSEM:
    def __init__(self, projector: ShiftAddProjector, images: np.ndarray, weights: np.ndarray | None,
                 subsets: int) -> None:
        numbers = projector.geometry.view_numbers
        subsets = min(subsets, len(numbers))  # a view study's 1 or 3 views: one subset per view
        w = np.ones(images.shape, dtype=np.float32) if weights is None else weights
        psf = projector.psf_sigma_px
        self.index = [np.arange(s, len(numbers), subsets) for s in range(subsets)]
        self.ops = [FIMicOperator(ShiftAddProjector(projector.geometry.subset([numbers[i] for i in index]),
                                                    projector.shape[0], bounds_um=projector.grid.bounds_um,
                                                    psf_sigma_px=psf[index] if np.ndim(psf) else psf), w[index])
                    for index in self.index]
        self.data = [images[index] * w[index] for index in self.index]
        self.inv_sensitivity = [reciprocal(op.rmatvec(op.weights.ravel())) for op in self.ops]
        self.volume = np.where(projector.ones_adjoint > 0, uniform_level(projector, images), 0).astype(np.float32)
        self.scored_views = self.index[0]
        self._first = self.ops[0].matvec(self.volume.reshape(-1)).reshape(self.ops[0].dimsd)

    def step(self) -> None:
        flat = self.volume.reshape(-1)
        for s, (op, data, inv) in enumerate(zip(self.ops, self.data, self.inv_sensitivity)):
            estimate = self._first if s == 0 else op.matvec(flat).reshape(op.dimsd)
            ratio = np.divide(data, estimate, out=np.zeros_like(estimate), where=estimate > 0)
            multiplicative_update(flat, op.rmatvec(ratio.ravel()), inv, np.float32(1))
        self._first = self.ops[0].matvec(flat).reshape(self.ops[0].dimsd)  # the next sweep's, and the score's

    def projection(self) -> np.ndarray:
        """A_S₀·x of the current iterate, the views ``scored_views``."""
        return self.ops[0].last_projection


class OSEM(HeldOutMethod):
    name = "osem"
    description = "Ordered-subset Richardson-Lucy (subsets of views), held-out-pixel stopping"
    Params = OSEMParams
    profiles = {"quick": {"iterations": 15}, "paper": {}}

    def solver(self, projector, images, weights, candidate):
        return _OSEM(projector, images, weights, self.params.subsets)
