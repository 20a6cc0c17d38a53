"""Beamlets displaced by plane Poiseuille flow (thesis §3.2.2, Eq. 3.4): along z (``poiseuille``) and tilted,
with both ends inside the volume (``tilted``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from bench.store.datasets import write_synthetic
from bench.simulation.flows import PoiseuilleFlow
from bench.core.plugins import Dataset
from bench.simulation.synthesis import SynthesisParams, SyntheticCase


@dataclass(frozen=True)
class PoiseuilleParams(SynthesisParams):
    """Sampling, beamlets and ground truth (see SynthesisParams) plus the laminar flow."""

    times_s: tuple[float, ...] = (0.0, 0.1)  # thesis: t₁ = 0.1 s
    u_max_um_s: float = 400.0  # centreline velocity, thesis: 0.4 mm/s
    channel_height_um: float = 1800.0  # H, walls at z = ±H/2
    rk4_step_s: float = 0.1  # one step is exact: u is constant along every path line


class Poiseuille(Dataset):
    name = "poiseuille"
    description = "6 Gaussian beamlets in laminar channel flow u(z) = u_max[1 − (2z/H)²], t = 0 and 0.1 s"
    Params = PoiseuilleParams
    profiles = {"quick": {"grid": 64}, "paper": {}}

    def flow(self, params: PoiseuilleParams) -> PoiseuilleFlow:
        return PoiseuilleFlow(u_max_um_s=params.u_max_um_s, height_um=params.channel_height_um)

    def case(self, params: PoiseuilleParams) -> SyntheticCase:
        return SyntheticCase(params, tuple(params.times_s), self.flow(params), params.rk4_step_s,
                             {"kind": "poiseuille", "u_max_um_s": params.u_max_um_s,
                              "channel_height_um": params.channel_height_um})

    def build(self, params: PoiseuilleParams, out_dir: Path, *, progress: bool = True) -> None:
        write_synthetic(self.name, self.description, self.case(params), out_dir, progress=progress)


@dataclass(frozen=True)
class TiltedParams(PoiseuilleParams):
    """Poiseuille flow with beamlets inclined to the optical axis and ending inside the volume (issue 11)."""

    beamlet_tilt_deg: float = 10.0  # within the views' ±11.5°: the central view sees each as a 174 µm streak
    beamlet_length_um: float = 1000.0  # along the axis: ends at z = ±492 µm, 400 µm inside the z faces


class Tilted(Poiseuille):
    name = "tilted"
    description = "6 beamlets tilted 10° in x, 1000 µm long, in laminar channel flow, t = 0 and 0.1 s"
    Params = TiltedParams
