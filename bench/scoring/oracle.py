"""The oracle: each method's best scored iterate, chosen by the engine with the truth, beside what the method chose.

A method picks its own stopping point (and weights) from the images alone;
the engine scores every iterate the method reports
(:class:`bench.scoring.evaluation.Monitor`). From that scored history this
takes, per target column, the iterate whose worst instant is best: the
figure the method would have reached had it known the truth. The method
never sees it. Columns per target (velocity RMS error, mask NRMSE):

* ``oracle_<column>``: the best iterate's value (worst instant);
* ``oracle_<column>_iteration``: that iterate's iteration;
* ``stop_gap_velocity_pct``, ``stop_gap_mask_nrmse_pct``: how far the returned volumes (the iterate
  the method returned, :attr:`bench.scoring.evaluation.Monitor.returned_iteration`) lie behind it, 100·(returned / oracle − 1) %; 0 when the
  method returned its oracle iterate.

All are NaN (empty) where the history has no value of the column: a
recording without truth, one instant without velocity, a method that
reports no iterates beyond its result (then the oracle is the result, gap 0).
"""

from __future__ import annotations

import math

import pandas as pd

from bench.core.columns import Column

# (result column, stem of the gap column, label, short label of the gap)
TARGETS = (
    ("velocity_rms_pct", "velocity", "velocity RMS error", "vel. gap"),
    ("mask_nrmse", "mask_nrmse", "NRMSE in beamlets", "NRMSE gap"),
)


def _columns() -> tuple[Column, ...]:
    out = []
    for column, stem, label, short in TARGETS:
        unit = "% u_max" if column.endswith("_pct") else ""
        out += [
            Column(f"oracle_{column}", f"oracle {label} (best scored iterate, by the truth)", unit, "lower", "job",
                   nan_ok=True, digits=".3g"),
            Column(f"oracle_{column}_iteration", f"iteration of the oracle {label}", "", "none", "job",
                   nan_ok=True, digits=".0f"),
            Column(f"stop_gap_{stem}_pct", f"{label} of the returned volumes over the oracle's, − 1", "%", "lower",
                   "job", nan_ok=True, digits=".3g", short=short),
        ]
    return tuple(out)


COLUMNS = _columns()


def worst_by_iteration(history: pd.DataFrame, column: str) -> pd.DataFrame:
    """Per scored iteration (index, ascending): ``value``, the worst instant's ``column`` (max: lower is better),
    and the latest ``wall_s`` and ``cpu_s`` of its instants where the history has them; empty without values."""
    if column not in history:
        return pd.DataFrame(columns=["value"])
    scored = history.dropna(subset=[column])
    clocks = {c: (c, "max") for c in ("wall_s", "cpu_s") if c in scored}
    return scored.groupby("iteration").agg(value=(column, "max"), **clocks).sort_index()


def oracle(history: pd.DataFrame, returned_iteration: int | None = None) -> dict[str, float]:
    """The columns of :data:`COLUMNS` from a scored ``history`` (iteration, instant and the target columns);
    ``returned_iteration`` is the scored iterate the method returned (None: the last one)."""
    out: dict[str, float] = {}
    for column, stem, _, _ in TARGETS:
        worst = worst_by_iteration(history, column)
        best = value = iteration = gap = math.nan
        if len(worst):
            iteration = worst["value"].idxmin()
            returned = returned_iteration if returned_iteration in worst.index else worst.index[-1]
            best, value = float(worst["value"].loc[iteration]), float(worst["value"].loc[returned])
            gap = 100.0 * (value / best - 1.0) if best > 0 else (0.0 if value == best else math.inf)
        out[f"oracle_{column}"] = best
        out[f"oracle_{column}_iteration"] = float(iteration)
        out[f"stop_gap_{stem}_pct"] = gap
    return out
