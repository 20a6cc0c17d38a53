"""The quality each method reaches, and how soon, on small fixed problems (tracked, not timed).

``ReachedQuality``: the in-memory Poiseuille problem with EIs binned 8× (56
px) and a 32³ eval grid; every registered method runs its quick profile, the
neural fields shortened to 150 iterations of 512 rays × 32 samples (hash: a
2¹⁵ table) to stay within the asv timeout. The figures are the engine's
(bench.scoring.evaluation, every metric plug-in): the beamlet-mask NRMSE at t = 0.1 s
and the velocity RMS error. A rise flags a change that made a method worse.

``TimeToQuality``: at quick size (EIs binned 4×, 64³ eval grid) each
classical and neural method runs its unchanged quick profile, scored by the
engine at the profile's cadence; the figures are the wall seconds
(:mod:`bench.scoring.time_to_quality`, scoring excluded) at which the velocity error
first falls to 5 % and 2 % of u_max and the beamlet-mask NRMSE to 0.06, NaN
(shown n/a) when the profile never gets there. Wall time depends on the
machine's load: compare runs made under the same conditions.
"""

from __future__ import annotations

import math

from bench.scoring.evaluation import Evaluator, Monitor
from bench.core.registry import default_registry
from bench.scoring import time_to_quality as reached_at  # a module: asv would take a time_* function for a benchmark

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


TIMED_METHODS = ["mart", "sart", "rld", "hash", "fourier"]


def _quiet(done: int, total: int) -> None:
    """No progress bar."""


class TimeToQuality:
    params = TIMED_METHODS
    param_names = ["method"]
    timeout = 1800  # setup_cache trains both neural fields at quick size

    def setup_cache(self) -> dict[str, dict[str, float]]:
        """The time-to-quality columns of every method, computed once for all ``track_`` figures, s."""
        problem, truth = poiseuille_case(binning=4, grid=64)
        registry = default_registry()
        metrics = [registry.get("metrics", m)() for m in registry.names("metrics")]
        out = {}
        for name in TIMED_METHODS:
            cls = registry.get("methods", name)
            monitor = Monitor(Evaluator(metrics, problem, truth))
            recon = cls(cls.make_params("quick")).reconstruct(problem, progress=_quiet, monitor=monitor)
            monitor.final(recon.iterations, recon.volumes)
            out[name] = reached_at.time_to_quality(monitor.history(recon.history))
        return out

    @staticmethod
    def _seconds(times: dict[str, dict[str, float]], name: str, column: str) -> float:
        value = times[name][column]
        return value if math.isfinite(value) else math.nan

    def track_time_to_velocity_5pct(self, times: dict[str, dict[str, float]], name: str) -> float:
        return self._seconds(times, name, "time_to_velocity_5pct_wall")

    def track_time_to_velocity_2pct(self, times: dict[str, dict[str, float]], name: str) -> float:
        return self._seconds(times, name, "time_to_velocity_2pct_wall")

    def track_time_to_mask_nrmse_006(self, times: dict[str, dict[str, float]], name: str) -> float:
        return self._seconds(times, name, "time_to_mask_nrmse_006_wall")

    track_time_to_velocity_5pct.unit = "s"
    track_time_to_velocity_2pct.unit = "s"
    track_time_to_mask_nrmse_006.unit = "s"
