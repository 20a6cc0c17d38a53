"""The leaderboard: one row per (dataset, method), the headline columns, best per column, the floor.

Built from a result table and its declared columns (:mod:`bench.core.columns`):
every ``headline`` column, per-instant columns taken at the job's worst
instant (a method is only as good for velocimetry as its worse volume; a mean
would let the one-view z-smear, exact at t₀ where the beamlets lie along the
optical axis, hide its failure at t₁); per-pair and per-job columns have one
value a job. "Best" is among the real methods; the baselines are the floor. Baseline methods
(``Method.baseline``) are the floor: a real method that does not beat the best
baseline of its dataset on a headline column is flagged for that column.
With repetitions (a ``repeat`` column, ``--repeat N``) a row holds the median over them, and its cells the
95 % bootstrap interval and a tie mark (:mod:`bench.report.summary`).
"""

from __future__ import annotations

import json
import math
import textwrap
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pandas as pd

from bench.core.columns import Column
from bench.report.summary import summarise
from bench.scoring.intervals import MEANINGFUL, MIN_INTERVAL


TERMINAL_COLUMNS = 100  # characters: the width the terminal leaderboard reads at
BASELINE_MARK = "°"
TIE_MARK = "="  # a real method whose rank below the best is not significant (bench.scoring.intervals.tied)


@dataclass(frozen=True)
class Leaderboard:
    """``frame`` has columns dataset, method, baseline and one per headline column (in ``columns``)."""

    frame: pd.DataFrame
    columns: tuple[Column, ...]
    summary: pd.DataFrame | None = None
    """Per dataset × method × column: median, interval, rank, ``p_best``, ``tie`` (:mod:`bench.report.summary`);
    None without repetitions."""

    @property
    def repeats(self) -> int:
        """The most repetitions of any (dataset, method)."""
        return int(self.frame["repeats"].max()) if "repeats" in self.frame and len(self.frame) else 1

    @cached_property
    def _by_key(self) -> dict[tuple[str, str, str], dict]:
        records = self.summary.to_dict("records") if self.summary is not None else []
        return {(str(r["dataset"]), str(r["method"]), str(r["column"])): r for r in records}

    def stats(self, dataset: str, method: str, column: Column) -> dict:
        """The summary row of ``method`` on ``dataset`` for ``column`` ({} without one)."""
        return self._by_key.get((str(dataset), str(method), column.name), {})

    def best(self, dataset: str, column: Column) -> str | None:
        """The method with the best finite value of ``column`` on ``dataset`` (None when no direction or no
        finite value: a target no method reached has no best)."""
        values = pd.to_numeric(self.frame[column.name], errors="coerce")
        rows = self.frame[(self.frame["dataset"] == dataset) & np.isfinite(values)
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


def _repetitions(ok: pd.DataFrame, columns: tuple[Column, ...]) -> pd.DataFrame:
    """One row per (dataset, method, repetition): each column's value of that job (per-instant columns at its
    worst instant)."""
    rows = []
    for (dataset, method, repeat), group in ok.groupby(["dataset", "method", "repeat"], sort=False):
        row = {"dataset": dataset, "method": method, "baseline": bool(group["baseline"].iloc[0]),
               "repeat": int(repeat)}
        for column in columns:
            values = pd.to_numeric(group[column.name], errors="coerce")
            row[column.name] = _worst(values, column) if column.scope == "instant" else float(values.iloc[0])
        rows.append(row)
    return pd.DataFrame(rows, columns=["dataset", "method", "baseline", "repeat", *(c.name for c in columns)])


def build(table: pd.DataFrame, declared: tuple[Column, ...], *, every: bool = False) -> Leaderboard:
    """The leaderboard of the successful jobs of ``table``: its headline columns (``every``: all declared), the
    median over the repetitions (``repeat`` column; none: one) and, with several, their summary
    (:mod:`bench.report.summary`)."""
    columns = tuple(c for c in declared if (c.headline or every) and c.name in table)
    names = [c.name for c in columns]
    if not len(table) or "status" not in table:
        return Leaderboard(pd.DataFrame(columns=["dataset", "method", "baseline", *names]), columns)
    ok = table[table["status"] == "ok"].copy()
    if "baseline" not in ok:
        ok["baseline"] = False
    ok["repeat"] = pd.to_numeric(ok["repeat"], errors="coerce").fillna(0) if "repeat" in ok else 0
    repetitions = _repetitions(ok, columns)
    frame = repetitions.groupby(["dataset", "method"], sort=False).agg(
        {"baseline": "first", "repeat": "count", **{name: "median" for name in names}}).reset_index()
    frame = frame.rename(columns={"repeat": "repeats"})[["dataset", "method", "baseline", *names, "repeats"]]
    frame = frame.sort_values(["dataset", "baseline", "method"], kind="stable").reset_index(drop=True)
    repeated = bool(len(frame)) and int(frame["repeats"].max()) > 1  # one repetition: the frame says it all
    return Leaderboard(frame, columns, summarise(repetitions, columns) if repeated else None)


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


def _fitting_groups(widths: list[int]) -> list[list[int]]:
    """Column indices in groups that each print within :data:`TERMINAL_COLUMNS` (the method, column 0, in
    every group; a column wider than that alone gets a group of its own)."""
    groups: list[list[int]] = []
    used = TERMINAL_COLUMNS
    for i, width in enumerate(widths[1:], start=1):
        if used + 2 + width > TERMINAL_COLUMNS:
            groups.append([0])
            used = 2 + widths[0]
        groups[-1].append(i)
        used += 2 + width
    return groups or [[0]]


def _compact(value: float) -> str:
    """A bound of an interval in three significant digits (whole numbers from 1000 on)."""
    return f"{value:.0f}" if abs(value) >= 1000 else f"{value:.3g}"


def _interval_text(stats: dict, column: Column, wide: bool) -> str:
    """`` [low,high]`` of a summary row with an interval ("" without one), compact unless ``wide``."""
    low, high = stats.get("low", math.nan), stats.get("high", math.nan)
    if not (isinstance(low, float) and isinstance(high, float) and math.isfinite(low) and math.isfinite(high)):
        return ""
    text = column.text if wide else _compact
    return f" [{text(low)},{text(high)}]"


def _repetition_notes(board: Leaderboard, shown: list[Column]) -> list[str]:
    """The legend of the medians and intervals, and per dataset P(the best beats the second) per column."""
    notes = [f"median of up to {board.repeats} repetitions (camera noise, calibration error and method seed "
             f"redrawn) [95 % bootstrap interval, from {MIN_INTERVAL} repetitions]; {TIE_MARK} tied with the "
             f"best: P(best beats it) < {MEANINGFUL:g} or the intervals overlap"]
    summary = board.summary
    if summary is None:
        return notes
    for dataset in board.frame["dataset"].unique():
        second = summary[(summary["dataset"] == dataset) & (summary["rank"] == 2)]
        parts = []
        for column in shown:
            rows = second[second["column"] == column.name]
            best = board.best(dataset, column)
            if len(rows) and best is not None and math.isfinite(p := float(rows["p_best"].iloc[0])):
                parts.append(f"{column.short_label} {best}>{rows['method'].iloc[0]} {p:.2f}")
        if parts:
            notes.append(f"{dataset}: P(best beats second): " + "; ".join(parts))
    return notes


def leaderboard_text(table: pd.DataFrame, declared: tuple[Column, ...], *, wide: bool = False) -> str:
    """The leaderboard as plain text, one block per dataset (``*`` marks the best real method per dataset and
    column, ``!`` a real method at or below the floor of the baselines, ``°`` a baseline), then one line per
    failed job and per metric warning.

    By default it reads at :data:`TERMINAL_COLUMNS`: the headline columns with short labels, their units in a
    second header row, and a legend; ``wide`` shows every declared column with its full heading. Columns
    without a value for any job are left out in both.
    """
    if not len(table):
        return "no results"
    board = build(table, declared, every=wide)
    shown = [c for c in board.columns if board.frame[c.name].notna().any()]
    shown = [c for c in shown if c.scope != "job"] + [c for c in shown if c.scope == "job"]
    header = [["method", *(c.heading if wide else c.short_label for c in shown)]]
    if not wide and any(c.unit for c in shown):
        header.append(["", *(f"[{c.unit}]" if c.unit else "" for c in shown)])
    blocks: dict[str, list[list[str]]] = {}
    best = {(dataset, c.name): board.best(dataset, c) for dataset in board.frame["dataset"].unique() for c in shown}
    for row in board.frame.to_dict("records"):
        flagged = {c.name for c in board.below_floor(row["dataset"], row["method"])}
        cells = [row["method"] + (BASELINE_MARK if row["baseline"] else "")]
        for column in shown:
            stats = board.stats(row["dataset"], row["method"], column)
            mark = "*" if best[row["dataset"], column.name] == row["method"] else ""
            mark += TIE_MARK if stats.get("tie") in (True,) else ""  # a bool, numpy's included
            mark += "!" if column.name in flagged else ""
            cells.append(column.text(row[column.name]) + _interval_text(stats, column, wide) + mark)
        blocks.setdefault(row["dataset"], []).append(cells)
    rows = [r for dataset_rows in blocks.values() for r in dataset_rows]
    widths = [max(len(x) for x in col) for col in zip(*header, *rows)]
    conditions = imaging_conditions(table)
    lines: list[str] = []
    for group in [list(range(len(widths)))] if wide else _fitting_groups(widths):
        def line(cells: list[str]) -> str:
            return ("  " + "  ".join(cells[i].ljust(widths[i]) for i in group)).rstrip()

        lines += [""] if lines else []
        lines += [line(cells) for cells in header]
        for dataset, dataset_rows in blocks.items():
            lines.append(f"{dataset}" + (f" ({conditions[dataset]} imaging)" if dataset in conditions else ""))
            lines += [line(cells) for cells in dataset_rows]
    notes = [f"* best real method of the dataset; ! worse than the best baseline (the floor); {BASELINE_MARK} "
             "a baseline; per-instant columns at the worst instant"]
    if board.repeats > 1:
        notes += _repetition_notes(board, shown)
    if not wide:
        legend = "; ".join(f"{c.short_label} = {c.label}" for c in shown if c.short and c.short != c.label)
        notes.append((f"{legend}; " if legend else "") + "--wide shows every column")
    failed = table[table["status"] != "ok"].drop_duplicates("job_key")
    notes += [f"failed: {row.method} on {row.dataset}: {row.error}" for row in failed.itertuples()]
    if "metric_warnings" in table:
        notes += [f"warning: {row.method} on {row.dataset}: {warning}"
                  for row in table.drop_duplicates("job_key").itertuples()
                  for warning in str(row.metric_warnings or "").splitlines()]
    for text in notes:
        lines += [text] if wide else textwrap.wrap(text, TERMINAL_COLUMNS, subsequent_indent="  ", break_on_hyphens=False)
    return "\n".join(lines)
