"""FluidNeRF with Fourier positional encoding: the Kelly & Thurow baseline (thesis §4.4).

enc(x) = [x, sin(2^k πx), cos(2^k πx)], k < 12, into a 12 × 400 ReLU MLP,
trained with the same rays, samples, iterations and optimiser as ``hash``.

The learning rate differs: 5e-4, NeRF's rate for deep ReLU MLPs. Measured on
a 3-view, binning-8 problem (80 iterations of 256 rays × 16 samples, the
12 × 400 network): projection SSIM 0.66 at 5e-4, 0.43 at 2e-3 and 0.05 at
the hash grid's 1e-2, where the network does not train at all. The quick
profile's 4 × 128 network trains best at 2e-3 (volume SSIM 0.93 against
0.85 at 5e-4 after 600 iterations, binning 4); the quick profile stops at 400.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

from bench.errors import ParameterError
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
    # quick: 512 rays × 24 samples (37 % of 1024 × 32) keeps the quick Poiseuille figures (mask NRMSE 0.131
    # against 0.129, velocity error 71 % against 69 % of u_max: it never separates the instants either way);
    # with the sampling below 0.130 and 65 %, in 17 s instead of 33 s on 2 cores.
    profiles = {
        "quick": {"iterations": 400, "rays": 512, "samples": 24, "depth": 4, "width": 128, "learning_rate": 2e-3,
                  "eval_every": 100, "ray_sampling": "intensity", "depth_sampling": "occupancy"},
        "paper": {},
    }

    def encoding(self):
        return partial(FourierEncoding, self.params.frequencies), "fourier"
