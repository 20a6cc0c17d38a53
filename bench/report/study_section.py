"""The report's study section: a sweep's table, heat map or lines per swept key, and its headline panels."""

from __future__ import annotations

import math
from functools import cached_property
from typing import Any, Callable

import numpy as np
import pandas as pd

from bench.core.columns import Column
from bench.report import figures, leaderboard
from bench.report import html as kit
from bench.report.content import FIGURE_NAMES, SCOPE_ORDER, best_index
from bench.report.jobs import JobView, finite, value_order, view_count


class StudySection:
    """The study part of :class:`bench.report.page.Report` (a mixin: it uses the report's table, columns,
    jobs, ``declared``, ``datasets``, ``jobs_of``, ``anchor`` and ``all_views``)."""

    def _study(self) -> str:
        study = self.study
        title = f"Study: {study.get('title', study.get('name', ''))}"
        anchor = self.anchor(2, "study", title)
        metric = str(study.get("metric", ""))
        instant = int(study.get("instant", 0))
        parts = [f"<p>Metric <code>{kit.escape(metric)}</code> at instant t{kit.escape(instant)}; rows "
                 f"<code>{kit.escape(study.get('rows', '—'))}</code>, columns <code>{kit.escape(study.get('columns') or '—')}</code>."
                 "</p>"]
        column = (self.declared(metric) or Column(metric, metric)) if metric in self.table else None
        if column is None:
            parts.append(kit.note(f"The results have no column {metric!r}: the study table is omitted."))
        for dataset in self.datasets():
            jobs = [j for j in self.jobs_of(dataset) if j.labels]
            if not jobs:
                continue
            parts.append(f"<h3>{kit.escape(dataset)}</h3>")
            if column is not None:
                parts.append(self._study_tables(jobs, study, column, instant))
            times = [(j.label, float(v), j.colour) for j in jobs
                     if j.ok and finite(v := j.value(FIGURE_NAMES.wall_time))]
            if times:
                labels, seconds, colours = zip(*times)
                parts.append("<h4>Time per job</h4>" + kit.image(figures.time_bars(labels, seconds, colours),
                                                             "wall time per job"))
        return f'<section class="study" id="{anchor}"><h2>{kit.escape(title)}</h2>{"".join(parts)}</section>'

    def _study_tables(self, jobs: list[JobView], study: dict[str, Any], column: Column, instant: int) -> str:
        """A 2-D table and heat map per method (rows × columns given), else per swept key a table and plot of
        the study metric and the headline columns against the key (:meth:`_study_headlines`)."""
        ok = [j for j in jobs if j.ok]

        def at_instant(job: JobView) -> float:
            return float(job.value(column.name, instant))

        rows_key, columns_key = study.get("rows"), study.get("columns")
        parts = []
        if rows_key and columns_key and any(rows_key in j.labels and columns_key in j.labels for j in ok):
            for method in dict.fromkeys(j.method for j in ok):
                points = [j for j in ok if j.method == method and rows_key in j.labels and columns_key in j.labels]
                grid = self._pivot(points, rows_key, columns_key, at_instant)
                parts.append(f"<h4>{kit.escape(method)}: {kit.escape(column.label)} over {kit.escape(rows_key)} × {kit.escape(columns_key)}</h4>")
                parts.append(self._pivot_html(grid, rows_key, column))
                parts.append(kit.image(figures.study_heatmap(grid, rows=rows_key, columns=columns_key,
                                                          metric=column.heading), f"{column.label} heat map"))
            return "".join(parts)
        keys = list(dict.fromkeys([k for k in (rows_key,) if k] + [k for j in ok for k in j.labels]))
        colours = {j.method: figures.method_colour(j.method) for j in ok}
        for key in keys:
            points = [j for j in ok if key in j.labels]
            if not points:
                continue
            table = self._pivot(points, key, None, at_instant)
            parts.append(f"<h4>{kit.escape(column.label)} against {kit.escape(key)}</h4>")
            parts.append(self._pivot_html(table, key, column))
            counts = [view_count(v, self.all_views) for v in table.index] if key == "views" else []
            positions = counts if counts and None not in counts else None
            image = figures.study_lines(table, colours, key=key, metric=column.heading, positions=positions,
                                        x_label="number of views" if positions is not None else None)
            parts.append(kit.image(image, f"{column.label} vs {key}"))
            parts.append(self._study_headlines(points, key, positions))
        if not parts:
            parts.append(kit.note("No successful study point: the study table is empty."))
        return "".join(parts)

    @cached_property
    def job_headlines(self) -> pd.DataFrame:
        """The headline columns of each successful job, indexed by job key, as the leaderboard takes them
        (per-instant columns at the job's worst instant)."""
        board = leaderboard.build(self.table.assign(method=self.table["job_key"]), self.columns)
        return board.frame.set_index("method")[[c.name for c in board.columns]]

    def _study_headlines(self, points: list[JobView], key: str, positions: list[int] | None) -> str:
        """Small multiples of every headline column with a value against ``key``, one line per method (the
        mean over the jobs that share a value of ``key``); "" when there is none."""
        frame = self.job_headlines
        panels = []
        for name in sorted(frame.columns, key=lambda n: SCOPE_ORDER.index(self.declared(n).scope)):
            table = self._pivot(points, key, None, lambda j: frame.at[j.key, name] if j.key in frame.index
                                else math.nan)
            if np.isfinite(table.to_numpy(dtype=float)).any():
                panels.append((self.declared(name), table))
        if not panels:
            return ""
        baselines = {j.method for j in points if j.baseline}
        image = figures.study_panels(panels, baselines, key=key, positions=positions,
                                     x_label="number of views" if positions is not None else None)
        caption = ("<p>Every headline column against the swept value: one line per method in its colour, baselines "
                   "dashed; per-instant columns at the job's worst instant, as in the leaderboard; a job without "
                   "a finite value (a quality never reached) has no point.</p>")
        return f"<h4>Headline columns against {kit.escape(key)}</h4>" + kit.image(image, f"headline columns vs {key}") + caption

    def _pivot(self, points: list[JobView], rows_key: str, columns_key: str | None,
               value: Callable[[JobView], float]) -> pd.DataFrame:
        """``value`` of each job with the ``rows_key`` values as index and the ``columns_key`` values (or the
        methods) as columns, both in the swept values' natural order (the mean where jobs share a cell)."""
        records = [{"row": j.labels[rows_key], "column": j.labels[columns_key] if columns_key else j.method,
                    "value": float(value(j))} for j in points]
        frame = pd.DataFrame(records)
        order_rows = sorted(dict.fromkeys(frame["row"]), key=value_order(rows_key, self.all_views))
        order_columns = sorted(dict.fromkeys(frame["column"]), key=value_order(columns_key or "method",
                                                                                 self.all_views))
        table = frame.groupby(["row", "column"], sort=False)["value"].mean().unstack("column")
        return table.reindex(index=order_rows, columns=order_columns)

    @staticmethod
    def _pivot_html(table: pd.DataFrame, rows_key: str, column: Column) -> str:
        values = table.to_numpy(dtype=float)
        best = best_index(list(values.ravel()), column)
        columns = list(table.columns)
        rows = []
        for i, index in enumerate(table.index):
            cells = [kit.Cell(kit.escape(index), ("text",))]
            for j in range(len(columns)):
                flat = i * len(columns) + j
                cells.append(kit.Cell(kit.escape(column.text(values[i, j])), ("best",) if flat in best else ()))
            rows.append(("", cells))
        return kit.table([rows_key, *(str(c) for c in columns)], rows)
