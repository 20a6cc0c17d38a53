"""Six beamlets in a near-wall turbulent channel flow at Re_τ = 5200 (thesis §3.2.2, Table 3.3).

The thesis advected the beamlets through JHTDB channel5200; offline, a
synthetic solenoidal field with the Lee & Moser mean, rms and shear-stress
profiles stands in for it (:class:`bench.simulation.channel_turbulence.SyntheticChannelFlow`). Set
``velocity_file`` to a gridded cutout (.npz/.h5: x, y, z in µm, u, v, w in
µm/s on [z, y, x]; x streamwise, y spanwise, z wall-normal with the wall at
``wall_z_um``) to use real DNS data instead.

t₁ is 0.013 δ/U_b, half the thesis' 0.026: at 0.026 the beamlets at
x = +500 µm move 200–275 µm downstream and their cores leave the 1.5 mm
field of view. The RK4 step is the thesis' 0.00325 δ/U_b (4 steps).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from bench.store.datasets import write_synthetic
from bench.simulation.channel_turbulence import SyntheticChannelFlow
from bench.simulation.flows import Flow, GriddedFlow
from bench.core.plugins import Dataset
from bench.simulation.synthesis import SynthesisParams, SyntheticCase


@dataclass(frozen=True)
class TurbulentParams(SynthesisParams):
    """Sampling, beamlets and ground truth (see SynthesisParams) plus the channel flow."""

    map_stride: int = 8  # coarsest lattice (48 µm at 256³): the fluctuations' wavelengths reach down to 121 µm
    times_convective: tuple[float, ...] = (0.0, 0.013)  # instants in δ/U_b (thesis: 0.026, see above)
    dt_convective: float = 0.00325  # RK4 step in δ/U_b (thesis)
    re_tau: float = 5200.0
    half_height_um: float = 9000.0  # δ: the box is the lower 10 % of an 18 mm channel
    nu_m2_s: float = 1.0e-6  # water at 20 °C
    wall_z_um: float = -900.0  # wall distance y_w = z − wall_z
    flow_seed: int = 0  # random modes of the synthetic field
    modes_per_axis: int = 3  # wavenumbers per axis, potential and scale family
    velocity_file: str = ""  # gridded velocity cutout replacing the synthetic field


class Turbulent(Dataset):
    name = "turbulent"
    description = "6 Gaussian beamlets in a synthetic near-wall channel flow, Re_tau 5200, t = 0 and 0.013 δ/U_b"
    Params = TurbulentParams
    profiles = {"quick": {"grid": 64}, "paper": {}}

    def channel(self, params: TurbulentParams) -> SyntheticChannelFlow:
        """The synthetic field (also the source of the scales when a cutout is used)."""
        return SyntheticChannelFlow(seed=params.flow_seed, re_tau=params.re_tau, half_height_um=params.half_height_um,
                                    nu_m2_s=params.nu_m2_s, wall_z_um=params.wall_z_um,
                                    modes_per_axis=params.modes_per_axis)

    def flow(self, params: TurbulentParams) -> Flow:
        return GriddedFlow.load(params.velocity_file) if params.velocity_file else self.channel(params)

    def case(self, params: TurbulentParams) -> SyntheticCase:
        channel = self.channel(params)
        unit = channel.convective_time_s
        info = {
            "kind": "gridded cutout" if params.velocity_file else "synthetic channel",
            "convective_time_s": unit,
            "friction_velocity_um_s": channel.friction_velocity_um_s,
            "bulk_velocity_um_s": channel.bulk_velocity_um_s,
            "viscous_length_um": channel.viscous_length_um,
            "times_convective": list(params.times_convective),
        }
        return SyntheticCase(params, tuple(t * unit for t in params.times_convective), self.flow(params),
                             params.dt_convective * unit, info)

    def build(self, params: TurbulentParams, out_dir: Path, *, progress: bool = True) -> None:
        write_synthetic(self.name, self.description, self.case(params), out_dir, progress=progress)
