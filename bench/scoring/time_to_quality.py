"""Time to quality: when a job's scored history first reaches a stated quality (wall and CPU seconds).

Users choose between methods by the time to a usable result, not by the time
per iteration. From the engine-scored history (one row per reported iterate
and instant, see :class:`bench.scoring.evaluation.Monitor`) this takes, for each
target, the method's wall and CPU time at the first iterate whose worst
instant meets it; ``inf`` when scored iterates exist and none does; NaN
(empty) when the history scores no value of the target's column (a recording
without truth, one instant without velocity, a baseline without iterates). Targets: velocity RMS error
≤ 5 % and ≤ 2 % of u_max, beamlet-mask NRMSE ≤ 0.06 (RLD reaches 0.045 on
quick Poiseuille, a one-view z-smear 0.077).
"""

from __future__ import annotations

import math

import pandas as pd

from bench.core.columns import Column
from bench.scoring.oracle import worst_by_iteration

# (result column, threshold, column-name stem, label, short label): "at most threshold" is reached.
TARGETS = (
    ("velocity_rms_pct", 5.0, "velocity_5pct", "velocity error ≤ 5 %", "to vel. 5%"),
    ("velocity_rms_pct", 2.0, "velocity_2pct", "velocity error ≤ 2 %", "to vel. 2%"),
    ("mask_nrmse", 0.06, "mask_nrmse_006", "NRMSE in beamlets ≤ 0.06", "to NRMSE"),
)

COLUMNS = tuple(
    Column(f"time_to_{stem}_{clock}", f"{clock} time to {label}", "s", "lower", "job",
           headline=(stem == "velocity_5pct" and clock == "wall"), nan_ok=True, digits=".3g",
           short=short if clock == "wall" else "")
    for _, _, stem, label, short in TARGETS for clock in ("wall", "cpu")
)


def time_to_quality(history: pd.DataFrame) -> dict[str, float]:
    """The time columns of :data:`COLUMNS` from a scored ``history`` (iteration, instant, wall_s, cpu_s, …)."""
    out: dict[str, float] = {}
    for column, threshold, stem, _, _ in TARGETS:
        reached = math.nan, math.nan
        worst = worst_by_iteration(history, column)
        if len(worst) and {"wall_s", "cpu_s"} <= set(worst):
            reached = math.inf, math.inf
            hit = worst[worst["value"] <= threshold]
            if len(hit):
                reached = float(hit["wall_s"].iloc[0]), float(hit["cpu_s"].iloc[0])
        out[f"time_to_{stem}_wall"], out[f"time_to_{stem}_cpu"] = reached
    return out
