"""Six beamlets in an axisymmetric stagnation-point flow against a wall: the thesis' chapter 5 jet.

The experiment (thesis §5.1, Huck et al.) tagged a 3 × 2 grid of beamlets
near the wall of an impinging jet and imaged it again Δt = 200 µs later.
Here the flow near the stagnation point is Homann's exact solution
(:class:`bench.simulation.flows.StagnationFlow`) with the wall at the lower z face and
the jet axis on the optical axis: the beamlets spread radially (u_r = a·r·f′)
and are pushed towards the wall (u_z = −2√(aν)·f), so they deform in 3D.

Strain rate: the thesis reports no velocity, so a = 350 s⁻¹ is chosen to
give the thesis' synthetic displacement scale (Poiseuille: 40 µm, about
half a beamlet FWHM, clearly resolved): outside the boundary layer the
outer beamlets (r = 559 µm) move r(e^{aΔt} − 1) = 40.5 µm outwards in
200 µs. Then √(ν/a) = 53 µm (f′ = 0.99 at 1.94·√(ν/a) = 104 µm from the
wall) and the fluid 1.8 mm from the wall falls by 231 µm (≈ 1.8 mm·(1 −
e^{−2aΔt})): the beamlets' upper ends at z = 900 µm reach z ≈ 670 µm at t₁.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from bench.store.datasets import write_synthetic
from bench.simulation.flows import StagnationFlow
from bench.core.plugins import Dataset
from bench.simulation.synthesis import SynthesisParams, SyntheticCase


@dataclass(frozen=True)
class StagnationJetParams(SynthesisParams):
    """Sampling, beamlets and ground truth (see SynthesisParams) plus the stagnation flow."""

    times_s: tuple[float, ...] = (0.0, 200e-6)  # thesis §5.1: Δt = 200 µs
    strain_rate_s: float = 350.0  # a, 1/s (see the module docstring)
    nu_m2_s: float = 1.0e-6  # water at 20 °C
    wall_z_um: float = -900.0  # the lower z face of the volume; fluid above
    axis_x_um: float = 0.0  # jet axis
    axis_y_um: float = 0.0
    rk4_step_s: float = 50e-6  # 4 steps; the flow map changes on 1/a = 2.9 ms


class StagnationJet(Dataset):
    name = "stagnation_jet"
    description = "6 Gaussian beamlets in Homann stagnation-point flow against a wall, a = 350/s, t = 0 and 200 µs"
    Params = StagnationJetParams
    profiles = {"quick": {"grid": 64}, "paper": {}}

    def flow(self, params: StagnationJetParams) -> StagnationFlow:
        return StagnationFlow(strain_rate_s=params.strain_rate_s, nu_m2_s=params.nu_m2_s,
                              wall_z_um=params.wall_z_um, axis_x_um=params.axis_x_um, axis_y_um=params.axis_y_um)

    def case(self, params: StagnationJetParams) -> SyntheticCase:
        flow = self.flow(params)
        return SyntheticCase(params, tuple(params.times_s), flow, params.rk4_step_s,
                             {"kind": "homann stagnation point", "strain_rate_s": params.strain_rate_s,
                              "boundary_layer_um": flow.boundary_layer_um,
                              "wall_shear": flow.profile.wall_shear,
                              "displacement_thickness_um":
                                  flow.profile.displacement_thickness * flow.boundary_layer_um})

    def build(self, params: StagnationJetParams, out_dir: Path, *, progress: bool = True) -> None:
        write_synthetic(self.name, self.description, self.case(params), out_dir, progress=progress)
