"""The summary of a run's repetitions: per dataset × method × headline column the median, the 95 % bootstrap
interval, the rank and whether it ties with the best (``summary.csv`` in the run folder).

Built from the leaderboard's values per repetition (one per job: per-instant columns at the job's worst
instant) with :mod:`bench.scoring.intervals`. Among the real methods of a dataset (baselines are the floor,
never ranked) the best median of a column ranks 1; every other real method gets ``p_best``, the probability
that a repetition of the best beats one of its own, and ``tie`` when that rank is not significant
(:func:`bench.scoring.intervals.tied`). With fewer than :data:`bench.scoring.intervals.MIN_INTERVAL`
repetitions there are no intervals and no ties.
"""

from __future__ import annotations

import math

import pandas as pd

from bench.core.columns import Column
from bench.scoring.intervals import median_interval, probability_of_improvement, tied

SUMMARY_FILE = "summary.csv"
SUMMARY_COLUMNS = ("dataset", "method", "baseline", "column", "better", "n", "median", "low", "high", "rank",
                   "p_best", "tie")


def summarise(repetitions: pd.DataFrame, columns: tuple[Column, ...]) -> pd.DataFrame:
    """The long summary table (:data:`SUMMARY_COLUMNS`) of ``repetitions`` (columns dataset, method, baseline,
    repeat and one per column of ``columns``)."""
    rows = []
    for dataset, of_dataset in repetitions.groupby("dataset", sort=False):
        groups = {str(m): g for m, g in of_dataset.groupby("method", sort=False)}
        baseline = {m: bool(g["baseline"].iloc[0]) for m, g in groups.items()}
        for column in columns:
            samples = {m: pd.to_numeric(g[column.name], errors="coerce").to_numpy(float) for m, g in groups.items()}
            intervals = {m: median_interval(values) for m, values in samples.items()}
            real = [m for m in groups if not baseline[m] and math.isfinite(intervals[m].median)]
            sign = {"lower": 1.0, "higher": -1.0}.get(column.better)
            real = sorted(real, key=lambda m: sign * intervals[m].median) if sign is not None else []
            best = real[0] if real else None
            for method, interval in intervals.items():
                p_best, tie = math.nan, None
                if best is not None and method in real and method != best:
                    p_best = probability_of_improvement(samples[best], samples[method], column.better)
                    if interval.known and intervals[best].known:
                        tie = tied(intervals[best], interval, p_best)
                rows.append({"dataset": dataset, "method": method, "baseline": baseline[method],
                             "column": column.name, "better": column.better, "n": interval.n,
                             "median": interval.median, "low": interval.low, "high": interval.high,
                             "rank": real.index(method) + 1 if method in real else None,
                             "p_best": p_best, "tie": tie})
    return pd.DataFrame(rows, columns=list(SUMMARY_COLUMNS))
