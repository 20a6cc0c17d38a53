"""FluidNeRF with Fourier positional encoding: the Kelly & Thurow baseline (thesis §4.4).

enc(x) = [x, sin(2^k πx), cos(2^k πx)], k < 12, into a 12 × 400 ReLU MLP,
trained with the same rays, samples, iterations and optimiser as ``hash``.

The learning rate differs: 5e-4, NeRF's rate for deep ReLU MLPs. Measured on
a 3-view, binning-8 problem (80 iterations of 256 rays × 16 samples, the
12 × 400 network): projection SSIM 0.66 at 5e-4, 0.43 at 2e-3 and 0.05 at
the hash grid's 1e-2, where the network does not train at all.

The quick profile is chosen by measurement within the hash quick profile's
budget (docs/neural.md, *Quick profiles*): 6 frequencies, a 3 × 64 network,
800 iterations at 2e-3. With the thesis' 12 frequencies the finest features
have a period of 1.8 µm on a 24 µm grid and the small network never
separated the two instants (velocity error 65 % of u_max); with 6 (finest
period 112 µm, beamlet FWHM 90 µm) it reaches 11 % and a beamlet-mask NRMSE
of 0.065, the hash quick profile's 8.9 % and 0.080.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

from bench.core.errors import ParameterError
from bench.neural.fourier_encoding import FourierEncoding
from bench.neural.method import FieldParams, NeuralMethod


@dataclass(frozen=True)
class FourierParams(FieldParams):
    """Fourier-encoded FluidNeRF (Kelly & Thurow; thesis §4.4)."""

    learning_rate: float = 5e-4  # NeRF (Mildenhall et al. 2020); see the module docstring
    frequencies: int = 12  # L_x, thesis §4.4
    depth: int = 12  # hidden layers, thesis §4.4
    width: int = 400  # neurons per hidden layer, thesis §4.4

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 1 <= self.frequencies <= 20:
            raise ParameterError(f"frequencies must lie in 1..20, not {self.frequencies}")


class Fourier(NeuralMethod):
    name = "fourier"
    description = "FluidNeRF neural field, Fourier positional encoding, 12 × 400 MLP (Kelly & Thurow)"
    Params = FourierParams
    profiles = {
        # quick: docs/neural.md, Quick profiles (measured against the hash quick profile's budget)
        "quick": {"iterations": 800, "rays": 512, "samples": 24, "frequencies": 6, "depth": 3, "width": 64,
                  "learning_rate": 2e-3, "eval_every": 100, "ray_sampling": "intensity", "depth_sampling": "occupancy"},
        # medium (``reproduce thesis``: binning 2, 128³, 12 µm voxels): 8 frequencies (finest period 28 µm)
        "medium": {"iterations": 2000, "rays": 1024, "samples": 32, "frequencies": 8, "depth": 3, "width": 64,
                   "learning_rate": 2e-3, "eval_every": 250,
                   "ray_sampling": "intensity", "depth_sampling": "occupancy"},
        "paper": {},
    }

    def encoding(self):
        return partial(FourierEncoding, self.params.frequencies), "fourier"
