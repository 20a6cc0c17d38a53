"""The report's study section: a sweep's table, heat map or lines per swept key, and its headline panels."""

from __future__ import annotations

import math
from functools import cached_property
from typing import Any, Callable

import numpy as np
import pandas as pd

from bench.core.columns import Column
from bench.core.params import BUDGET
from bench.report import figures, leaderboard
from bench.report import html as kit
from bench.report.content import FIGURE_NAMES, SCOPE_ORDER, best_index
from bench.report.jobs import JobView, finite, json_dict, value_order, view_count
from bench.scoring.intervals import MIN_INTERVAL, median_interval, probability_of_improvement, tied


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
                parts.append(self._verdict(jobs, study, column, instant))
                parts.append(self._opening_figures(jobs, column, instant))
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
            table, low, high = self._interval_pivot(points, key, at_instant)
            repeated = bool(np.isfinite(low.to_numpy(dtype=float)).any())
            parts.append(f"<h4>{kit.escape(column.label)} against {kit.escape(key)}</h4>")
            if repeated:
                parts.append("<p>The median of each point's repetitions, with its 95 % bootstrap interval in brackets "
                             "and as error bars.</p>")
            parts.append(self._pivot_html(table, key, column, (low, high) if repeated else None))
            counts = [view_count(v, self.all_views) for v in table.index] if key == "views" else []
            positions = counts if counts and None not in counts else None
            image = figures.study_lines(table, colours, key=key, metric=column.heading, positions=positions,
                                        x_label="number of views" if positions is not None else None,
                                        interval=(low, high) if repeated else None)
            parts.append(kit.image(image, f"{column.label} vs {key}"))
            parts.append(self._study_headlines(points, key, positions))
        if not parts:
            parts.append(kit.note("No successful study point: the study table is empty."))
        return "".join(parts)

    def _opening_figures(self, jobs: list[JobView], column: Column, instant: int) -> str:
        """The verdict's two figures, where the study has what they need: the metric against each method's
        measured wall time over the swept budgets, and against the photon budget of the images (the datasets'
        ``photons_peak``) at the operating point's budget; medians with 95 % intervals as error bars."""
        ok = [j for j in jobs if j.ok]
        parts = []
        budgeted = [j for j in ok if BUDGET in j.labels]  # a baseline has no budget: one point at its own time
        if len({j.labels[BUDGET] for j in budgeted}) >= 2:
            def wall_time(group: list[JobView]) -> float:
                return float(np.median([float(j.value(FIGURE_NAMES.wall_time)) for j in group]))

            lines = self._lines(budgeted, lambda j: None if j.baseline else j.labels[BUDGET], wall_time, column,
                                instant)
            parts.append(f"<h4>{kit.escape(column.label)} against wall time</h4>" + kit.image(
                figures.verdict_lines(lines, x_label="wall time per job (s; median over repetitions)",
                                      metric=column.heading), f"{column.label} against wall time") +
                "<p>One point per method and budget (<code>time_budget_s</code>): the job's wall time and the "
                "median of its repetitions with the 95 % bootstrap interval; baselines (no budget) dashed.</p>")
        # the budget of the points that do not sweep it: their methods' own time_budget_s
        unswept = {json_dict(j.value("params")).get(BUDGET) for j in ok if BUDGET not in j.labels}
        operating = [j for j in ok if BUDGET not in j.labels or j.labels[BUDGET] in unswept]
        photons = [j for j in operating if finite(_photons(j))]
        if len({_photons(j) for j in photons}) >= 2:
            lines = self._lines(photons, _photons, lambda js: _photons(js[0]), column, instant)
            budget = ", ".join(f"{b:g} s" for b in sorted(b for b in unswept if b is not None))
            parts.append(f"<h4>{kit.escape(column.label)} against the photon budget</h4>" + kit.image(
                figures.verdict_lines(lines, x_label="photons per pixel of dye fluorescence (photons_peak)",
                                      metric=column.heading), f"{column.label} against the photon budget") +
                f"<p>The operating point's budget{(' (' + budget + ')') if budget else ''}, one point per photon "
                "budget of the images (a preset such as low_light counts by its photons): the median of the "
                "repetitions with the 95 % bootstrap interval; baselines dashed.</p>")
        return "".join(parts)

    @staticmethod
    def _lines(jobs: list[JobView], group: Callable[[JobView], Any], x: Callable[[list[JobView]], float],
               column: Column, instant: int) -> list[figures.Line]:
        """One :class:`figures.Line` per method: its jobs grouped by ``group``, at ``x`` of each group, ordered by
        x; the median and 95 % interval of ``column`` at ``instant`` over a group."""
        lines = []
        for method in dict.fromkeys(j.method for j in jobs):
            mine = [j for j in jobs if j.method == method]
            groups: dict[Any, list[JobView]] = {}
            for j in mine:
                groups.setdefault(group(j), []).append(j)
            points = sorted((x(js), median_interval([float(j.value(column.name, instant)) for j in js]))
                            for js in groups.values())
            xs, intervals = [p[0] for p in points], [p[1] for p in points]
            lines.append(figures.Line(method, figures.method_colour(method), mine[0].baseline, xs,
                                      [i.median for i in intervals], [i.low for i in intervals],
                                      [i.high for i in intervals]))
        return lines

    @staticmethod
    def _verdict(jobs: list[JobView], study: dict[str, Any], column: Column, instant: int) -> str:
        """One sentence per value of every swept key (``rows`` first): the real method with the best median of
        the study metric, its 95 % interval, and the probability that it beats the runner-up (a tie when the
        rank is not significant, :func:`bench.scoring.intervals.tied`); "" without a ranked column."""
        if column.better not in ("lower", "higher"):
            return ""
        values: dict[tuple[str, Any], dict[str, list[float]]] = {}
        keys = list(dict.fromkeys([k for k in (study.get("rows"),) if k] + [k for j in jobs for k in j.labels]))
        for key in keys:
            for j in jobs:
                if j.ok and not j.baseline and key in j.labels:
                    values.setdefault((key, j.labels[key]), {}).setdefault(j.method, []).append(
                        float(j.value(column.name, instant)))
        sentences = []
        for key, row in sorted(values, key=lambda cell: (keys.index(cell[0]), value_order(cell[0], None)(cell[1]))):
            methods = values[key, row]
            intervals = ((median_interval(v), m) for m, v in methods.items())
            ranked = sorted(((i, m) for i, m in intervals if i.n), key=lambda item: item[0].median,
                            reverse=column.better == "higher")
            if len(ranked) < 2:
                continue
            (first, best), (second, runner) = ranked[:2]
            p = probability_of_improvement(methods[best], methods[runner], column.better)
            bounds = f" [{column.text(first.low)}, {column.text(first.high)}]" if first.known else ""
            if min(first.n, second.n) < MIN_INTERVAL:
                verdict = f"{best} ahead of {runner} (fewer than {MIN_INTERVAL} repetitions: the rank is not tested)"
            elif tied(first, second, p):
                verdict = f"{best} and {runner} tie (P = {p:.2f} that {best} is better)"
            else:
                verdict = f"{best} beats {runner} (P = {p:.2f})"
            sentences.append(f"<li>{kit.escape(key)} = {kit.escape(row)}: {kit.escape(verdict)}, with "
                             f"{kit.escape(column.label)} {kit.escape(column.text(first.median))}{kit.escape(bounds)}"
                             f"{kit.escape(' ' + column.unit if column.unit else '')} (median of {first.n}) against "
                             f"{kit.escape(column.text(second.median))}.</li>")
        if not sentences:
            return ""
        return (f"<p><strong>Verdict</strong> at instant t{instant}, real methods only (median and 95 % bootstrap "
                f"interval over the repetitions):</p><ul>{''.join(sentences)}</ul>")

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

    def _interval_pivot(self, points: list[JobView], key: str, value: Callable[[JobView], float]
                        ) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
        """Like :meth:`_pivot` (methods as columns), the median of the jobs that share a cell (a point's
        repetitions) and the bounds of its 95 % bootstrap interval (NaN below three repetitions)."""
        cells: dict[tuple[Any, str], list[float]] = {}
        for j in points:
            cells.setdefault((j.labels[key], j.method), []).append(float(value(j)))
        intervals = {cell: median_interval(values) for cell, values in cells.items()}
        template = self._pivot(points, key, None, value)
        out = []
        for part in ("median", "low", "high"):
            table = template.copy()
            for (row, method), interval in intervals.items():
                table.loc[row, method] = getattr(interval, part)
            out.append(table)
        return out[0], out[1], out[2]

    @staticmethod
    def _pivot_html(table: pd.DataFrame, rows_key: str, column: Column,
                    interval: tuple[pd.DataFrame, pd.DataFrame] | None = None) -> str:
        values = table.to_numpy(dtype=float)
        best = best_index(list(values.ravel()), column)
        columns = list(table.columns)
        rows = []
        for i, index in enumerate(table.index):
            cells = [kit.Cell(kit.escape(index), ("text",))]
            for j in range(len(columns)):
                flat = i * len(columns) + j
                text = column.text(values[i, j])
                if interval is not None and np.isfinite(interval[0].iat[i, j]):
                    text += f" [{column.text(interval[0].iat[i, j])}, {column.text(interval[1].iat[i, j])}]"
                cells.append(kit.Cell(kit.escape(text), ("best",) if flat in best else ()))
            rows.append(("", cells))
        return kit.table([rows_key, *(str(c) for c in columns)], rows)


def _photons(job: JobView) -> float:
    """Photons per pixel of the job's images (its dataset's ``photons_peak``) where a camera draws them, else NaN."""
    params = json_dict(job.value("dataset_params"))
    value = params.get("photons_peak")
    return float(value) if params.get("camera") and isinstance(value, (int, float)) else math.nan
