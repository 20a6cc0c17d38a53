"""The SSIM each method reaches on a small fixed problem (tracked, not timed).

The in-memory Poiseuille problem with EIs binned 8× (56 px) and a 32³ eval
grid; every registered method runs its quick profile, the neural fields
shortened to 150 iterations of 512 rays × 32 samples (hash: a 2¹⁵ table) to
stay within the asv timeout. The SSIM is the run's metric (plug-in
``ssim``, percentile normalisation) at t = 0.1 s. A drop flags a change that
made a method worse.
"""

from __future__ import annotations

from bench.registry import default_registry

from benchmarks import poiseuille_problem

SHORT_TRAINING = {"iterations": 150, "rays": 512, "samples": 32, "eval_every": 150}
OVERRIDES = {"hash": {**SHORT_TRAINING, "log2_table_size": 15}, "fourier": SHORT_TRAINING}


class ReachedSSIM:
    params = default_registry().names("methods")
    param_names = ["method"]
    timeout = 300

    def setup(self, name: str) -> None:
        self.problem = poiseuille_problem(binning=8, grid=32)
        registry = default_registry()
        cls = registry.get("methods", name)
        self.method = cls(cls.make_params("quick", OVERRIDES.get(name, {})))
        self.ssim = registry.get("metrics", "ssim")()

    def track_ssim(self, name: str) -> float:
        volumes = self.method.reconstruct(self.problem, progress=lambda done, total: None).volumes  # no bar
        instant = 1
        return self.ssim.compute(volumes[instant], self.problem.ground_truth[instant], self.problem, instant)["ssim"]

    track_ssim.unit = "SSIM"
