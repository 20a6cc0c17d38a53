"""The quality each method reaches on a small fixed problem (tracked, not timed).

The in-memory Poiseuille problem with EIs binned 8× (56 px) and a 32³ eval
grid; every registered method runs its quick profile, the neural fields
shortened to 150 iterations of 512 rays × 32 samples (hash: a 2¹⁵ table) to
stay within the asv timeout. The figures are the engine's (bench.evaluation,
every metric plug-in): the beamlet-mask NRMSE at t = 0.1 s and the velocity
RMS error. A rise flags a change that made a method worse.
"""

from __future__ import annotations

from bench.evaluation import Evaluator
from bench.registry import default_registry

from benchmarks import poiseuille_case

SHORT_TRAINING = {"iterations": 150, "rays": 512, "samples": 32, "eval_every": 150}
OVERRIDES = {"hash": {**SHORT_TRAINING, "log2_table_size": 15}, "fourier": SHORT_TRAINING}


class ReachedQuality:
    params = default_registry().names("methods")
    param_names = ["method"]
    timeout = 300

    def setup(self, name: str) -> None:
        self.problem, truth = poiseuille_case(binning=8, grid=32)
        registry = default_registry()
        cls = registry.get("methods", name)
        self.method = cls(cls.make_params("quick", OVERRIDES.get(name, {})))
        metrics = [registry.get("metrics", m)() for m in registry.names("metrics")]
        self.evaluator = Evaluator(metrics, self.problem, truth)

    def _scores(self) -> list[dict[str, float]]:
        volumes = self.method.reconstruct(self.problem, progress=lambda done, total: None).volumes  # no bar
        return self.evaluator.score(volumes).per_instant

    def track_mask_nrmse(self, name: str) -> float:
        return self._scores()[1]["mask_nrmse"]

    track_mask_nrmse.unit = "NRMSE"

    def track_velocity_rms(self, name: str) -> float:
        return self._scores()[1]["velocity_rms_pct"]

    track_velocity_rms.unit = "% u_max"
