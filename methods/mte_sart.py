"""MTE-SART: SART with motion-tracking enhancement (Novara, Batenburg & Scarano 2010), a joint method.

Every instant is reconstructed by SART (held-out stopping), the displacement
between instants is estimated from the reconstructions by slice-wise
correlation, each instant's next start is the mean of its own volume and its
neighbours' warped onto it, and SART runs again, ``rounds`` times in all
(:mod:`bench.recon.motion_tracking`). It returns the last round's volumes and
its displacement field (``Reconstruction.displacement_um``).

References
----------
S. Novara, K. J. Batenburg and F. Scarano, "Motion tracking-enhanced MART for
tomographic PIV", Meas. Sci. Technol. 21 (2010) 035401.
"""

from __future__ import annotations

from dataclasses import dataclass

from bench.core.errors import ParameterError
from bench.recon.motion_tracking import MotionTracking
from bench.recon.sart import SARTParams, SARTUpdate


@dataclass(frozen=True)
class MTESARTParams(SARTParams):
    """SART's settings (per round) and the rounds of motion tracking."""

    rounds: int = 3
    """Reconstructions in all: the first independent, each later one started from the motion-combined volumes."""
    inverse_iterations: int = 2
    """Fixed-point steps of the forward warp's inverse map Y = X − d(Y) (0: the plain X − d(X))."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.rounds < 1:
            raise ParameterError(f"rounds must be ≥ 1 (1: SART alone, with its field), not {self.rounds}")
        if self.inverse_iterations < 0:
            raise ParameterError(f"inverse_iterations must be ≥ 0 steps, not {self.inverse_iterations}")


class MTESART(MotionTracking, SARTUpdate):
    name = "mte_sart"
    description = "SART with motion-tracking enhancement: motion fed back into both instants (Novara et al. 2010)"
    Params = MTESARTParams
    profiles = {"quick": {"iterations": 40}, "paper": {}}
