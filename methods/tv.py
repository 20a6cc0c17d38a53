"""TV: non-negative 3-D total-variation reconstruction by Chambolle–Pock, weight and stop by held-out pixels.

    min_x ½‖R^½(A_W·x − W·b)‖² + λ·TV(x)   subject to x ≥ 0

with TV(x) = Σ |∇x|₂ (isotropic, forward differences, one voxel as unit)
and R = 1/(A_W·1) per pixel, SIRT's weighting of the fit (W: 0 on the
held-out pixels). PyProximal's ``PrimalDual`` (Chambolle & Pock 2011) runs
on K = [R^½A_W; γ·∇] with both blocks of norm ≤ L, L² = max(A_Wᵀ·W·1) (a
bound on ‖R^½A_W‖² by Schur's test, tight within a few % here), γ = L/√12,
so τ = μ = 0.99/(√2·L); x₀ is the uniform volume carrying the measured
intensity. (Scaling x by SIRT's C^½, as :mod:`methods.sirt` does, makes γ
as small as the least-seen voxel allows, and the TV dual then needs
hundreds of iterations to reach its bound.) The held-out minimum often
comes before the TV dual reaches its bound λ/γ, so the returned iterate is
an early-stopped primal–dual iterate rather than the TV minimiser, and
weights above the data's need return the same iterate; a primal step 16
times smaller than the dual's reaches the minimisers within the cap, but
gave higher truth errors on the test problem and ran to the cap more often.

λ is ``weight`` × the data's own scale s = mean |A_Wᵀ·R·W·b| over the seen
voxels (the gradient of the fit at x = 0, so the weights are
dimensionless); the weight is picked from ``weights`` by the held-out
error (the weakest whose error lies within ``weight_tolerance`` of the
lowest), the iteration count too (:mod:`bench.recon.holdout`). Per iteration
one forward and one back-projection; the held-out prediction follows from
the solver's projection of its extrapolated iterate x̄ = x + θ(x − x_old):
A·x_k = (A·x̄_k + θ·A·x_{k−1})/(1 + θ).

References
----------
A. Chambolle and T. Pock, "A first-order primal-dual algorithm for convex
problems with applications to imaging", J. Math. Imaging Vis. 40 (2011);
E. Y. Sidky, J. H. Jørgensen and X. Pan, "Convex optimization problem
prototyping for image reconstruction in computed tomography with the
Chambolle–Pock algorithm", Phys. Med. Biol. 57 (2012).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pylops
import pyproximal
from pyproximal.optimization.cls_primaldual import PrimalDual

from bench.core.errors import ParameterError
from bench.recon.classical import reciprocal, uniform_level
from bench.recon.operator import FIMicOperator, ray_sums
from bench.recon.projector import ShiftAddProjector
from bench.recon.regularised import HeldOutMethod, HeldOutParams

THETA = 1.0


@dataclass(frozen=True)
class TVParams(HeldOutParams):
    """TV settings; ``iterations`` is the most per weight tried, ``relaxation`` is unused."""

    iterations: int = 100
    """Most Chambolle–Pock iterations per instant and weight."""
    weights: str = "0.03,0.1,0.3,1"
    """TV weights to choose from by held-out error, dimensionless (× the data's scale s), comma-separated."""
    eval_every: int = 5
    """Hand the volumes to the engine for scoring every this many iterations."""
    weight_tolerance: float = 0.05
    """Relative held-out error within which a weaker weight counts as good as the best and is preferred
    (docs/decisions.md, "Tolerances of CGLS and TV")."""

    def __post_init__(self) -> None:
        super().__post_init__()
        try:
            values = [float(w) for w in str(self.weights).split(",")]
        except ValueError:
            values = []
        if not values or not all(math.isfinite(w) and w > 0 for w in values):
            raise ParameterError(f"weights must be comma-separated numbers > 0, not {self.weights!r}")


class _TV:
    def __init__(self, projector: ShiftAddProjector, images: np.ndarray, weights: np.ndarray | None,
                 weight: float) -> None:
        self.op = FIMicOperator(projector, weights)
        rays, sensitivity = ray_sums(self.op)
        row = np.sqrt(reciprocal(rays))
        data = (row * (images if weights is None else images * weights)).ravel()
        fit = pylops.Diagonal(row.ravel(), dtype="float32") @ self.op
        seen = sensitivity.ravel() > 0
        back = fit.rmatvec(data)
        lam = weight * float(np.abs(back[seen]).mean()) if seen.any() else 0.0
        norm = math.sqrt(max(float(sensitivity.max()), 1e-30))
        gamma = norm / math.sqrt(12.0)
        gradient = pylops.Gradient(projector.shape, edge=False, kind="forward", dtype="float32")
        start = np.where(seen, uniform_level(projector, images), 0).astype(np.float32)
        self.solver = PrimalDual()
        step = 0.99 / (math.sqrt(2.0) * norm)  # τ·μ·‖K‖² ≤ 0.98
        self.x, self.xhat, self.y = self.solver.setup(
            pyproximal.Box(lower=0),
            pyproximal.VStack([pyproximal.L2(b=data), pyproximal.L21(ndim=3, sigma=lam / gamma)],
                              nn=[data.size, 3 * start.size]),
            pylops.VStack([fit, np.float32(gamma) * gradient]), x0=start, tau=step, mu=step,
            theta=THETA, gfirst=False)
        self._projection = self.op.last_projection  # A·x₀, from the setup's objective

    @property
    def volume(self) -> np.ndarray:
        return self.x.reshape(self.op.dims)

    def step(self) -> None:
        self.x, self.xhat, self.y = self.solver.step(self.x, self.xhat, self.y)
        self._projection = (self.op.last_projection + THETA * self._projection) / (1 + THETA)

    def projection(self) -> np.ndarray:
        return self._projection


class TV(HeldOutMethod):
    name = "tv"
    description = "Non-negative 3-D TV (PyProximal Chambolle–Pock), weight and iterations by held-out pixels"
    Params = TVParams
    profiles = {"quick": {"iterations": 60}, "paper": {}}

    def candidates(self) -> list[float | None]:
        return sorted(float(w) for w in str(self.params.weights).split(","))  # weakest first

    def solver(self, projector, images, weights, candidate):
        return _TV(projector, images, weights, candidate)
