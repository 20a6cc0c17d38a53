"""FluidNeRF with a multiresolution hash encoding (thesis §3.1, Table 4.3).

Paper defaults are the optimised configuration of thesis Table 4.3: L = 12
levels of F = 2 features, T = 2¹⁹, N_min = 64, N_max = 512, MLP 3 × 64;
4000 iterations of 2048 rays × 64 samples (Table 3.1), Adam with exponential
decay to 0.1 of the initial rate over the run.

The learning rate is 1e-2 (instant-NGP's rate for hash tables), not Table
3.1's 1e-4. Measured here on a 19-view, binning-4 Poiseuille problem with the
quick profile (600 iterations, 64³ eval grid): at 1e-4 nothing is learnt
(features start at ±1e-4 and Adam moves them by about the rate per step;
projection SSIM 0.15, volume SSIM 0.05); at 1e-3 the projections fit
(projection SSIM 0.95, volume SSIM 0.91) but the field stays the average of
the two instants (centre-line displacement 0.6 µm for a true 40 µm); at 1e-2
projection SSIM 0.99, volume SSIM 0.90 / 0.92 and displacement 32 µm.
"""

from __future__ import annotations

from functools import partial

from bench.neural.hash_encoding import make_hash_encoding, resolve_implementation
from bench.neural.method import HASH_QUICK_PROFILE, HashParams, NeuralMethod


class Hash(NeuralMethod):
    name = "hash"
    description = "FluidNeRF neural field, multiresolution hash encoding (Müller et al. 2022; thesis Table 4.3)"
    Params = HashParams
    # quick: 768 rays × 24 samples (37 % of the points of 1024 × 48) keeps the quick Poiseuille figures (uniform
    # sampling: mask NRMSE 0.114 against 0.121, velocity error 14 % against 13 % of u_max; 512 × 32: 0.124, 15 %);
    # with the sampling below 0.080 and 8.9 %, in 26 s instead of 45 s on 2 cores.
    profiles = {
        "quick": {"iterations": 600, **HASH_QUICK_PROFILE},
        # medium (``reproduce thesis``: binning 2, 128³): the paper network, a quarter of the paper batch, half its
        # iterations, sampling where the signal is (docs/thesis.md)
        "medium": {"iterations": 2000, "rays": 1024, "samples": 32, "eval_every": 250,
                   "ray_sampling": "intensity", "depth_sampling": "occupancy"},
        "paper": {},
    }

    def encoding(self):
        p = self.params
        implementation = resolve_implementation(p.implementation, p.device)
        return partial(make_hash_encoding, p.layout(), implementation, p.seed), implementation
