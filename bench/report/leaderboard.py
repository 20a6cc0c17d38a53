"""The leaderboard: one row per (dataset, method), the headline columns, best per column, the floor.

Built from a result table and its declared columns (:mod:`bench.core.columns`):
every ``headline`` column, per-instant columns taken at the job's worst
instant (a method is only as good for velocimetry as its worse volume; a mean
would let the one-view z-smear, exact at t₀ where the beamlets lie along the
optical axis, hide its failure at t₁); per-pair and per-job columns have one
value a job. "Best" is among the real methods; the baselines are the floor. Baseline methods
(``Method.baseline``) are the floor: a real method that does not beat the best
baseline of its dataset on a headline column is flagged for that column.
"""

from __future__ import annotations

import json

import math
from dataclasses import dataclass

import pandas as pd

from bench.core.columns import Column


@dataclass(frozen=True)
class Leaderboard:
    """``frame`` has columns dataset, method, baseline and one per headline column (in ``columns``)."""

    frame: pd.DataFrame
    columns: tuple[Column, ...]

    def best(self, dataset: str, column: Column) -> str | None:
        """The method with the best value of ``column`` on ``dataset`` (None when no direction or no value)."""
        rows = self.frame[(self.frame["dataset"] == dataset) & self.frame[column.name].notna()
                          & ~self.frame["baseline"].astype(bool)]
        if column.better == "none" or not len(rows):
            return None
        values = rows.set_index("method")[column.name]
        return str(values.idxmax() if column.better == "higher" else values.idxmin())

    def below_floor(self, dataset: str, method: str) -> list[Column]:
        """Headline columns on which a real ``method`` is worse than the best baseline of ``dataset``
        (a tie, e.g. no rejected slice for either, is not flagged)."""
        rows = self.frame[self.frame["dataset"] == dataset]
        floor = rows[rows["baseline"]]
        mine = rows[rows["method"] == method]
        if not len(floor) or not len(mine) or bool(mine["baseline"].iloc[0]):
            return []
        flagged = []
        for column in self.columns:
            if column.better == "none" or column.scope == "job":
                continue
            value = mine[column.name].iloc[0]
            baselines = floor[column.name].dropna()
            if not len(baselines) or value is None or (isinstance(value, float) and math.isnan(value)):
                continue
            best_floor = baselines.max() if column.better == "higher" else baselines.min()
            if column.is_better(float(best_floor), float(value)):
                flagged.append(column)
        return flagged


def _worst(values: pd.Series, column: Column) -> float:
    """The worst value over the instants (the mean for columns without a direction); NaN when all are NaN."""
    values = values.dropna()
    if not len(values):
        return math.nan
    if column.better == "higher":
        return float(values.min())
    return float(values.max() if column.better == "lower" else values.mean())


def build(table: pd.DataFrame, declared: tuple[Column, ...]) -> Leaderboard:
    """The leaderboard of the successful jobs of ``table``."""
    columns = tuple(c for c in declared if c.headline and c.name in table)
    names = [c.name for c in columns]
    if not len(table) or "status" not in table:
        return Leaderboard(pd.DataFrame(columns=["dataset", "method", "baseline", *names]), columns)
    ok = table[table["status"] == "ok"].copy()
    if "baseline" not in ok:
        ok["baseline"] = False
    rows = []
    for (dataset, method), group in ok.groupby(["dataset", "method"], sort=False):
        row = {"dataset": dataset, "method": method, "baseline": bool(group["baseline"].iloc[0])}
        for column in columns:
            values = pd.to_numeric(group[column.name], errors="coerce")
            row[column.name] = _worst(values, column) if column.scope == "instant" else float(values.iloc[0])
        rows.append(row)
    frame = pd.DataFrame(rows, columns=["dataset", "method", "baseline", *names])
    frame = frame.sort_values(["dataset", "baseline", "method"], kind="stable").reset_index(drop=True)
    return Leaderboard(frame, columns)


def imaging_conditions(table: pd.DataFrame) -> dict[str, str]:
    """Each dataset's imaging preset(s) from its parameters (``dataset_params``), e.g. ``{"poiseuille": "lab"}``;
    datasets without imaging (recordings) are left out."""
    if "dataset_params" not in table:
        return {}
    out = {}
    for dataset, rows in table.groupby("dataset", sort=True):
        presets = sorted({str(json.loads(text).get("preset")) for text in rows["dataset_params"].dropna().unique()}
                         - {"None"})
        if presets:
            out[str(dataset)] = ", ".join(presets)
    return out


def leaderboard_text(table: pd.DataFrame, declared: tuple[Column, ...]) -> str:
    """The leaderboard as plain text (``*`` marks the best per dataset and column, ``!`` a real method at
    or below the floor of the baselines), then one line per failed job and per metric warning."""
    if not len(table):
        return "no results"
    board = build(table, declared)
    headers = ["dataset", "method", *[c.heading for c in board.columns]]
    lines = []
    for row in board.frame.itertuples(index=False):
        row = row._asdict()
        flagged = {c.name for c in board.below_floor(row["dataset"], row["method"])}
        cells = [row["dataset"], row["method"] + (" (baseline)" if row["baseline"] else "")]
        for column in board.columns:
            mark = "*" if board.best(row["dataset"], column) == row["method"] else ""
            mark += "!" if column.name in flagged else ""
            cells.append(column.text(row[column.name]) + mark)
        lines.append(cells)
    widths = [max(len(str(x)) for x in col) for col in zip(headers, *lines)]
    text = "\n".join("  ".join(str(x).ljust(w) for x, w in zip(cells, widths)) for cells in [headers, *lines])
    text += ("\n* best real method of the dataset; ! worse than the best baseline (the floor); "
             "per-instant columns at the worst instant")
    conditions = imaging_conditions(table)
    if conditions:
        text += "\nimaging: " + "; ".join(f"{dataset} {preset}" for dataset, preset in conditions.items())
    failed = table[table["status"] != "ok"].drop_duplicates("job_key")
    for row in failed.itertuples():
        text += f"\nfailed: {row.method} on {row.dataset}: {row.error}"
    if "metric_warnings" in table:
        for row in table.drop_duplicates("job_key").itertuples():
            for warning in str(row.metric_warnings or "").splitlines():
                text += f"\nwarning: {row.method} on {row.dataset}: {warning}"
    return text
