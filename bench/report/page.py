"""Self-contained HTML report of a run or a sweep: ``python -m bench report [RUN_ID|latest]``.

One HTML file per results folder (:mod:`bench.store.results`), readable offline:
inline kit.CSS, no script, every figure a PNG embedded as a ``data:`` URI, a
Content-Security-Policy that forbids any other resource, and every name,
parameter and error text escaped. The page opens with

* the leaderboard (:mod:`bench.report.leaderboard`): method × dataset with the
  headline columns, the best real method per column highlighted, the trivial
  baselines as the floor, a real method worse than the floor flagged;
* beside it wall time against the velocity error and the beamlet-mask NRMSE;
* the timings of a job that ran on a busy machine (load average above its cores) marked doubtful;

then, when the run folder holds them (``agreement.csv``,
``recovered_velocity.csv``), the agreement between methods, as for a
recording without ground truth; the sections handed to :func:`write_report`
(``extra_sections``); then per dataset the cost table, per instant the
metric table, XY slices at z = 0 µm and XZ slices at y = 250 µm (ground
truth beside each job, one colour scale per figure), x-profiles through the central beamlet with the
FWHM and isosurfaces at 0.5, 0.65 and 0.8 of the normalised intensity; the
convergence (the method's loss or residual and the engine's scores of its
iterates) against iteration and wall time, and the velocity profiles with
the velocity metrics; for a sweep the study table and plots, with every headline column against each
swept key; failed jobs,
metric warnings and the run's metadata. A section whose data are missing (no
ground truth, no artifact) is replaced by a note saying why.

Every table takes its columns, headings, number formats and best direction
from the columns the metrics declared (``artifacts/*/columns.json``,
:mod:`bench.core.columns`): per-instant tables the ``instant`` columns, velocity
tables the ``pair`` ones, cost tables the ``job`` ones; only the figures that
need one particular quantity name it, in :data:`FIGURE_NAMES`.

The page goes to ``<results>/reports/<run-id>/index.html`` beside the run
folder (:func:`default_report_path`). Volumes come from
``artifacts/<job>/volumes.npz`` (≤ 64³) and are shown after the run's
intensity normalisation (:mod:`bench.scoring.normalise`), so that [0, 1] is a
common colour scale. Every method has one colour
(:func:`bench.report.figures.method_colour`) in every figure.
"""

from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import pandas as pd

from bench.core.progress import progress_bar
from bench.report import leaderboard
from bench.report import figures
from bench.core.columns import Column
from bench.scoring.normalise import NORMALISATIONS, normalise_pair
from bench.core.problem import EvalGrid
from bench.scoring.profiles import PROFILE_NORMALISATION
from bench.core.files import atomic_write
from bench.report import html as kit
from bench.report.agreement_section import AgreementSection
from bench.report.content import FIGURE_NAMES, SCOPE_ORDER, best_index
from bench.report.study_section import StudySection
from bench.scoring.intervals import MEANINGFUL, MIN_INTERVAL
from bench.report.jobs import JobView, finite, json_dict, load_jobs
from bench.store.reader import StoredRun, find_run

REPORTS_ROOT: Path | None = Path(value) if (value := os.environ.get("FIMIC_BENCH_REPORTS")) else None
"""Where reports go when set: ``$FIMIC_BENCH_REPORTS/<run-id>/index.html``; unset, beside the run in its results
folder (:func:`default_report_path`)."""
REPORTS_FOLDER = "reports"  # <results>/reports/<run-id>/index.html
SLICE_Z_UM = 0.0  # XY slice depth
SLICE_Y_UM = 250.0  # XZ slice position: through the upper row of beamlets
MAX_FIGURE_JOBS = 8  # volume, profile, convergence and velocity figures: at most this many jobs (the best)
META_COLUMNS = ("profile", "views", "binning", "normalisation", "device", "threads", "threading_layer", "machine",
                "git_commit")
TRUTH_PREFIX = "truth_"  # a declared column truth_<name> is <name> computed on the ground truth: a table row
CHOICES = (("best_iteration", "returned iteration"), ("weight", "weight"), ("stopped", "stopped by"),
           ("stopped_by_time_budget", "time budget spent"))
"""The entries of a method's info (``info.json``) that say what it chose from the images alone, with headings."""




# ------------------------------------------------------------------ the jobs of a run


# ------------------------------------------------------------------ HTML pieces


def _swatch(job: JobView) -> str:
    """The job's label after a square of its colour, tagged when it is a baseline."""
    tag = '<span class="tag">(baseline)</span>' if job.baseline else ""
    return kit.coloured(job.label, job.colour) + tag


def _timing(column: Column) -> bool:
    """A timing a busy machine makes doubtful: a per-job column in seconds with a better direction (wall and
    CPU time, the times to quality; not the uncharged scoring time)."""
    return column.scope == "job" and column.unit == "s" and column.better != "none"


def _interval_html(stats: dict[str, Any], column: Column) -> str:
    """`` [low, high]`` of a summary row with an interval, and the tie mark with P(best beats it) in its
    tooltip; "" without an interval."""
    low, high = stats.get("low", math.nan), stats.get("high", math.nan)
    if not (finite(low) and finite(high)):
        return ""
    text = f' <span class="interval">[{kit.escape(column.text(low))}, {kit.escape(column.text(high))}]</span>'
    if stats.get("tie") in (True,):
        tip = f"tied with the best: P(best beats it) = {float(stats['p_best']):.2f}"
        text += f'<span class="tie" title="{kit.escape(tip)}">{kit.escape(leaderboard.TIE_MARK)}</span>'
    return text


def _value_cell(job: JobView, column: Column, text: str, classes: Sequence[str]) -> kit.Cell:
    """The cell of ``job``'s value ``text`` (HTML) of ``column``: a timing of a job on a busy machine is
    prefixed ≈, grey and italic, the load in its tooltip."""
    busy = job.busy if _timing(column) else ""
    if busy:
        return kit.Cell(f'<span title="{kit.escape(busy)}">≈ {text}</span>', (*classes, "busy"))
    return kit.Cell(text, tuple(classes))


# ------------------------------------------------------------------ the report
@dataclass
class Report(AgreementSection, StudySection):
    """The pieces of one run's report; :meth:`html` assembles the page."""

    run_dir: Path
    manifest: dict[str, Any]
    table: pd.DataFrame
    jobs: list[JobView]
    columns: tuple[Column, ...] = ()
    progress: bool = False
    toc: list[tuple[int, str, str]] = field(default_factory=list)
    ids: int = 0

    @classmethod
    def load(cls, run_dir: Path, *, progress: bool = False) -> "Report":
        run = StoredRun.open(run_dir)
        table = run.rows()
        jobs = load_jobs(run, table) if len(table) else []
        return cls(run.folder, run.manifest, table, jobs, run.columns(), progress)

    @property
    def all_views(self) -> int | None:
        """The number of views of the run's calibration (what ``views = all`` means), from its manifest."""
        views = self.manifest.get("view_numbers")
        return len(views) if views is not None else None

    # ---------------------------------------------------------- shared data
    @property
    def study(self) -> dict[str, Any]:
        """The sweep's study description (name, title, rows, columns, metric, instant); {} for a plain run."""
        info = self.manifest.get("study") or self.manifest.get("inputs", {}).get("study") or {}
        if not info and "study" in self.table:
            first = self.table.iloc[0]
            info = {"name": first["study"], "title": first.get("study_title", first["study"])}
        return dict(info)

    @cached_property
    def normalisation(self) -> str:
        """The run's normalisation when it is one of :data:`NORMALISATIONS`, else ``percentile``."""
        used = set(self.table["normalisation"].dropna()) if "normalisation" in self.table else set()
        if len(used) == 1 and (only := next(iter(used))) in NORMALISATIONS:
            return only
        return PROFILE_NORMALISATION

    def normalised(self, job: JobView, instant: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The job's reconstruction and truth at ``instant`` after the run's normalisation."""
        recon, truth = job.stored.volume("recon", instant), job.stored.volume("truth", instant)
        method = self.normalisation
        if truth is None and method == "lsq_gain":  # a gain onto the truth needs the truth
            method = "minmax"
        if recon is not None:
            recon = normalise_pair(recon, truth if truth is not None else recon, method)[0]
        if truth is not None:
            truth = normalise_pair(truth, truth, method)[1]
        return recon, truth

    def datasets(self) -> list[str]:
        return list(dict.fromkeys(job.dataset for job in self.jobs))

    def jobs_of(self, dataset: str) -> list[JobView]:
        return [job for job in self.jobs if job.dataset == dataset]

    def instants(self, dataset: str) -> list[tuple[int, float]]:
        rows = self.table[self.table["dataset"] == dataset]
        pairs = rows[["instant", "t_s"]].drop_duplicates("instant").sort_values("instant")
        return [(int(i), float(t)) for i, t in zip(pairs["instant"], pairs["t_s"])]

    def declared(self, name: str) -> Column | None:
        """The declared column ``name``, None when no job declared it."""
        return next((c for c in self.columns if c.name == name), None)

    def scoped(self, scope: str, jobs: list[JobView], instant: int | None = None) -> list[Column]:
        """The declared ``scope`` columns with a finite value for one of ``jobs`` (at ``instant``), headline
        columns first, otherwise in declaration order."""
        found = [c for c in self.columns if c.scope == scope and any(finite(j.value(c.name, instant)) for j in jobs)]
        return sorted(found, key=lambda c: not c.headline)

    @cached_property
    def ranking(self) -> Column | None:
        """The first headline per-instant column with a direction: picks the jobs the volume figures show."""
        return next((c for c in self.columns if c.headline and c.scope == "instant" and c.better != "none"), None)

    def new_id(self, kind: str, *parts: Any) -> str:
        """A unique element id: the slug of ``kind`` and ``parts`` and a running number."""
        self.ids += 1
        return kit.slug(kind, *parts, self.ids)

    def anchor(self, level: int, kind: str, title: str, *parts: Any) -> str:
        """A unique id for a section listed in the table of contents."""
        anchor = self.new_id(kind, *parts)
        self.toc.append((level, anchor, title))
        return anchor

    # ---------------------------------------------------------- page
    def html(self, extra_sections: Sequence[tuple[str, str]] = ()) -> str:
        """The page: header, leaderboard, contents, agreement between methods, the ``extra_sections`` (title,
        HTML body), study, datasets, failures, warnings, metadata."""
        head = [self._header(), self._leaderboard()]
        body = [self._agreement()]
        for title, section_body in extra_sections:
            body.append(kit.section("extra", self.anchor(2, "extra", title), title, section_body, 2))
        work = [(d, i, t) for d in self.datasets() for i, t in self.instants(d)]
        with progress_bar(total=len(work) + len(self.datasets()), desc="report", unit="section",
                          enabled=self.progress, leave=False) as bar:
            if self.study:
                body.append(self._study())
            for dataset in self.datasets():
                anchor = self.anchor(2, "dataset", f"Dataset {dataset}", dataset)
                parts = [f'<section class="dataset" id="{anchor}"><h2>{kit.escape("Dataset " + dataset)}</h2>',
                         self._dataset_params(dataset), self._cost(dataset)]
                for instant, t_s in self.instants(dataset):
                    parts.append(self._instant(dataset, instant, t_s))
                    bar.update()
                parts.append(self._convergence(dataset))
                parts.append(self._velocity(dataset))
                parts.append("</section>")
                body.append("".join(parts))
                bar.update()
            body.append(self._failed())
            body.append(self._warnings())
            body.append(self._metadata())
        toc = "".join(f'<li style="margin-left:{(level - 2) * 1.2}em"><a href="#{a}">{kit.escape(t)}</a></li>'
                      for level, a, t in self.toc)
        title = f"FIMic-Bench report: {self.run_dir.name}"
        return (
            "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f'<meta http-equiv="Content-Security-Policy" content="{kit.CSP}">'
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{kit.escape(title)}</title><style>{kit.CSS}</style></head><body>"
            f"{''.join(head)}<nav><h2>Contents</h2><ul>{toc}</ul></nav>{''.join(body)}</body></html>\n"
        )

    def _header(self) -> str:
        n_failed = sum(not job.ok for job in self.jobs)
        study = self.study
        lines = [f"<h1>{kit.escape('FIMic-Bench report: ' + self.run_dir.name)}</h1>"]
        if study:
            lines.append(f"<p><strong>{kit.escape('Study: ' + str(study.get('title', study.get('name', ''))))}</strong></p>")
        created = self.manifest.get("created", "unknown")
        lines.append(
            f"<p>{kit.escape(len(self.jobs))} job(s) on {kit.escape(len(self.datasets()))} dataset(s), {kit.escape(n_failed)} failed; "
            f"run created {kit.escape(created)}; volumes shown after the <code>{kit.escape(self.normalisation)}</code> "
            "intensity normalisation.</p>"
        )
        return "".join(lines)

    def _dataset_params(self, dataset: str) -> str:
        texts = sorted({job.param_text("dataset_params") for job in self.jobs_of(dataset)})
        return "".join(f"<p>Dataset parameters: <code>{kit.escape(t or 'defaults')}</code></p>" for t in texts)

    # ---------------------------------------------------------- leaderboard
    def _leaderboard(self) -> str:
        """Method × dataset with the headline columns, best and floor marked, and the time-quality figure."""
        title = "Leaderboard"
        anchor = self.anchor(2, "leaderboard", title)
        if not self.jobs:
            return kit.section("leaderboard", anchor, title, kit.note(
                "This run has no finished jobs yet: run it (again) to fill the report."), 2)
        groups = {j.key: j.group for j in self.jobs}
        board = leaderboard.build(self.table.assign(method=self.table["job_key"].map(groups)), self.columns)
        ordered = sorted(board.columns, key=lambda c: SCOPE_ORDER.index(c.scope))
        shown = [c for c in ordered if board.frame[c.name].notna().any()]
        omitted = [c.heading for c in ordered if c not in shown]
        by_label: dict[tuple[str, str], JobView] = {}
        for job in self.jobs:  # a point's first repetition stands for it
            by_label.setdefault((job.dataset, job.group), job)
        order = {key: k for k, key in enumerate(by_label)}  # the jobs' order: swept values by value
        records = sorted(board.frame.to_dict("records"),
                         key=lambda r: (r["dataset"], r["baseline"], order[(r["dataset"], r["method"])]))
        rows = []
        for row in records:
            dataset, label = row["dataset"], row["method"]
            flagged = {c.name for c in board.below_floor(dataset, label)}
            cells = [kit.Cell(kit.escape(dataset), ("text",)), kit.Cell(_swatch(by_label[(dataset, label)]), ("text",))]
            for column in shown:
                text, classes = kit.escape(column.text(row[column.name])), []
                text += _interval_html(board.stats(dataset, label, column), column)
                if board.best(dataset, column) == label:
                    classes.append("best")
                if column.name in flagged:
                    classes.append("floor")
                    text += '<span class="flag" title="not better than the best baseline">!</span>'
                cells.append(_value_cell(by_label[(dataset, label)], column, text, classes))
            rows.append(("baseline" if row["baseline"] else "", cells))
        parts = [kit.table(["dataset", "method", *(c.heading for c in shown)], rows) if rows else
                 kit.note("No job succeeded: the leaderboard is empty.")]
        parts.append(
            "<p>Per dataset: the best real method per column in <strong>bold green</strong>; grey rows marked "
            "(baseline) are trivial reconstructions, the floor; a red cell with "
            '<span class="flag">!</span> marks a real method worse than the best baseline of its '
            "dataset on that column. Per-instant columns are taken at the job's worst instant; time and memory "
            "are per job.</p>"
            "<p>The verdict rests on two columns: the velocity RMS error, the quantity MTV measures, and the "
            "NRMSE inside the beamlet mask, the intensity where the tags are; the figure below plots both "
            "against time. The mask SSIM rewards a smooth volume as much as a right one (under noise a z-smear "
            "can outscore RLD on it), and the ghost fraction and axial length error describe the limited-angle "
            "smear: they explain a ranking, they do not make it.</p>")
        if board.repeats > 1:
            parts.append(self._repetitions(board, shown))
        if omitted:
            parts.append(kit.note(f"Undefined for every job of this run, so not shown: {', '.join(omitted)}."))
        n_failed = sum(not j.ok for j in self.jobs)
        n_warnings = sum(len(j.warnings) for j in self.jobs)
        if n_failed or n_warnings:
            parts.append(f'<p>{n_failed} job(s) failed and are not ranked (<a href="#failed">failed jobs</a>); '
                         f'{n_warnings} metric warning(s) (<a href="#warnings">metric warnings</a>).</p>')
        busy = [j for j in self.jobs if j.busy]
        if busy:
            parts.append(kit.note(
                f"{len(busy)} of {len(self.jobs)} job(s) ran on a busy machine (1-minute load average before or after "
                f"the job above its core count, up to {max(j.load for j in busy):.1f}): their timings, marked ≈ in "
                "grey italics (the load in the tooltip), are doubtful."))
        parts.append(self._time_quality(records, board, by_label))
        return kit.section("leaderboard", anchor, title, "".join(parts), 2)

    def _repetitions(self, board: leaderboard.Leaderboard, shown: list[Column]) -> str:
        """What the medians and intervals are, and per dataset and column P(the best beats the second)."""
        rows = []
        summary = board.summary if board.summary is not None else pd.DataFrame(columns=["dataset", "rank"])
        for (dataset, column_name), second in summary[summary["rank"] == 2].groupby(["dataset", "column"],
                                                                                     sort=False):
            column = next((c for c in shown if c.name == column_name), None)
            best = board.best(str(dataset), column) if column is not None else None
            if best is None:
                continue
            row = second.iloc[0]
            verdict = "tie" if row["tie"] in (True,) else "significant" if row["tie"] in (False,) else "–"
            rows.append(("", [kit.Cell(kit.escape(dataset), ("text",)), kit.Cell(kit.escape(column.heading), ("text",)),
                              kit.Cell(kit.escape(best), ("text",)), kit.Cell(kit.escape(row["method"]), ("text",)),
                              kit.Cell(kit.escape(f"{float(row['p_best']):.2f}")),
                              kit.Cell(kit.escape(verdict), ("text",))]))
        caption = (f"<p>Each value is the median of up to {board.repeats} repetitions (each redraws the camera "
                   "noise, the calibration error and the method's seed), with its 95 % percentile bootstrap "
                   f"interval in brackets (from {MIN_INTERVAL} repetitions). A method marked "
                   f"{kit.escape(leaderboard.TIE_MARK)} ties with the best: the probability that a repetition of "
                   f"the best beats one of its own is below {MEANINGFUL:g}, or their intervals overlap. The plots "
                   "show the medians with the intervals as error bars; the figures per dataset show the first "
                   "repetition, the tables every one.</p>")
        table = kit.table(["dataset", "column", "best", "second", "P(best beats second)", "verdict"], rows) if rows else ""
        return caption + table

    def _time_quality(self, records: list[dict[str, Any]], board: leaderboard.Leaderboard,
                      by_label: dict[tuple[str, str], JobView]) -> str:
        """Wall time against the :data:`FIGURE_NAMES` quality columns, one point per leaderboard row."""
        title = "Time against quality"
        anchor = self.anchor(3, "timequality", title)
        names = set(board.frame.columns)
        time_column = self.declared(FIGURE_NAMES.wall_time)
        quality = [c for n in FIGURE_NAMES.quality
                   if (c := self.declared(n)) is not None and n in names and board.frame[n].notna().any()]
        if time_column is None or time_column.name not in names or not quality:
            return kit.section("timequality", anchor, title, kit.note(
                f"The run does not record {', '.join((FIGURE_NAMES.wall_time, *FIGURE_NAMES.quality))} as "
                "headline columns with values: the time-against-quality figure is omitted."))
        def bounds(row: dict[str, Any], column: Column) -> tuple[float, float]:
            stats = board.stats(row["dataset"], row["method"], column)
            return float(stats.get("low", math.nan)), float(stats.get("high", math.nan))

        points = [figures.Point(row["method"], row["dataset"], by_label[(row["dataset"], row["method"])].colour,
                                bool(row["baseline"]), float(row[time_column.name]),
                                {c.name: float(row[c.name]) for c in quality},
                                {c.name: bounds(row, c) for c in (time_column, *quality)})
                  for row in records]
        alt = f"Time against quality: {time_column.label} against " + " and ".join(c.label for c in quality)
        caption = ("<p>One point per method and dataset (values of the leaderboard): colour per method, marker per "
                   "dataset, hollow markers for the baselines. Down and to the left is better; a job without a "
                   "value (e.g. every slice rejected) has no point in that panel.</p>")
        image = figures.time_quality(points, time_column, quality)
        return kit.section("timequality", anchor, title, kit.image(image, alt) + caption)

    def _column_table(self, jobs: list[JobView], columns: list[Column], instant: int | None = None) -> str:
        """One row per job, one column per declared column, the best real job's value in bold; a column
        ``truth_<name>`` declared beside ``<name>`` is shown as the ground-truth row instead."""
        names = {c.name for c in columns}
        shown = [c for c in columns if not (c.name.startswith(TRUTH_PREFIX) and c.name[len(TRUTH_PREFIX):] in names)]
        rows = []
        if any(TRUTH_PREFIX + c.name in names for c in shown):
            cells = [kit.Cell("ground truth", ("text",)), kit.Cell("", ("text",))]
            for c in shown:
                known = [v for j in jobs if finite(v := j.value(TRUTH_PREFIX + c.name, instant))]
                cells.append(kit.Cell(kit.escape(c.text(known[0] if known else None)) if TRUTH_PREFIX + c.name in names else ""))
            rows.append(("truth", cells))
        real = [j.ok and not j.baseline for j in jobs]
        values = {c.name: [j.value(c.name, instant) for j in jobs] for c in shown}
        best = {c.name: best_index(values[c.name], c, real) for c in shown}
        for k, job in enumerate(jobs):
            status = "ok" if job.ok else '<a href="#failed">failed</a>'
            cells = [kit.Cell(_swatch(job), ("text",)), kit.Cell(status, ("text",))]
            cells += [_value_cell(job, c, kit.escape(c.text(values[c.name][k])), ("best",) if k in best[c.name] else ())
                      for c in shown]
            rows.append(("failed" if not job.ok else "baseline" if job.baseline else "", cells))
        return kit.table(["job", "status", *(c.heading for c in shown)], rows)

    def _cost(self, dataset: str) -> str:
        """The per-job columns (time, memory, iterations) of the dataset's jobs."""
        title = f"{dataset}: cost"
        anchor = self.anchor(3, "cost", title, dataset)
        jobs = self.jobs_of(dataset)
        columns = self.scoped("job", jobs)
        if not columns:
            return kit.section("cost", anchor, title, kit.note("No per-job columns (time, memory) were declared."))
        caption = "<p>Per job, all instants together; the best value of a real method in bold.</p>"
        return kit.section("cost", anchor, title, self._column_table(jobs, columns) + caption + self._choices(jobs))

    @staticmethod
    def _choices(jobs: list[JobView]) -> str:
        """What each method chose from the images alone (its info's :data:`CHOICES`); "" when none said."""
        keys = [(key, heading) for key, heading in CHOICES if any(key in j.stored.info for j in jobs)]
        if not keys:
            return ""
        rows = [("baseline" if j.baseline else "", [kit.Cell(_swatch(j), ("text",)), *(
            kit.Cell(kit.escape("" if (v := j.stored.info.get(key)) is None else str(v))) for key, _ in keys)])
            for j in jobs if j.ok and any(key in j.stored.info for key, _ in keys)]
        caption = ("<p>What each method chose without the truth, as it reports it (artifacts/&lt;job&gt;/info.json); "
                   "the iteration the truth would choose is the oracle column.</p>")
        return kit.table(["job", *(heading for _, heading in keys)], rows) + caption

    def _instant(self, dataset: str, instant: int, t_s: float) -> str:
        title = f"{dataset}, instant t{instant} = {kit.time_label(t_s)}"
        anchor = self.anchor(3, "instant", title, dataset, instant)
        jobs = self.jobs_of(dataset)
        return (f'<section class="instant" id="{anchor}"><h3>{kit.escape(title)}</h3>'
                f"{self._metrics(dataset, instant, jobs)}{self._slices(dataset, instant, jobs)}"
                f"{self._profiles(dataset, instant, jobs)}{self._isosurfaces(dataset, instant, jobs)}</section>")

    def _metrics(self, dataset: str, instant: int, jobs: list[JobView]) -> str:
        anchor = self.new_id("metrics", dataset, instant)
        columns = self.scoped("instant", jobs, instant)
        if not columns:
            return kit.section("metrics", anchor, "Metrics", kit.note(
                "No per-instant metrics: this run has no ground truth (or no job succeeded), so the metrics that "
                "compare with it are omitted."), 4)
        caption = ("<p>Every per-instant column the metrics declare, headline columns first; the best value of a "
                   "real method in bold (not for columns without a better direction, such as a width to compare "
                   "with the truth's); baselines in grey.</p>")
        return kit.section("metrics", anchor, "Metrics", self._column_table(jobs, columns, instant) + caption, 4)

    def _figure_jobs(self, jobs: list[JobView], instant: int | None,
                     stored: Callable[[JobView], bool] | None = None) -> tuple[list[JobView], str]:
        """The successful jobs of the first repetition with what a figure draws (default: a stored
        reconstruction at ``instant``), at most :data:`MAX_FIGURE_JOBS` (ranked by :attr:`ranking` at ``instant``, None: at its first instant
        with a value; shown in the jobs' order), and a note."""
        has = stored or (lambda j: j.stored.volume("recon", instant) is not None)
        candidates = [j for j in jobs if j.ok and has(j) and j.repeat == 0]  # a repetition: the same method
        column = self.ranking
        if len(candidates) <= MAX_FIGURE_JOBS or column is None:
            return candidates[:MAX_FIGURE_JOBS], ""
        sign = -1.0 if column.better == "higher" else 1.0
        ranked = sorted(candidates, key=lambda j: sign * float(v) if finite(v := j.value(column.name, instant))
                        else math.inf)
        chosen = set(id(j) for j in ranked[:MAX_FIGURE_JOBS])
        note = kit.note(f"{len(candidates)} jobs have data for this figure; it shows the {MAX_FIGURE_JOBS} with the "
                     f"best {column.label}.")
        return [j for j in candidates if id(j) in chosen], note

    def _volume_panels(self, jobs: list[JobView], instant: int) -> tuple[list[figures.Panel], EvalGrid | None, bool]:
        """Normalised volume panels, the truth first when stored; the grid; whether the truth is shown."""
        panels: list[figures.Panel] = []
        truth_shown = False
        for job in jobs:
            recon, truth = self.normalised(job, instant)
            if truth is not None and not truth_shown:
                panels.insert(0, figures.Panel("ground truth", truth, figures.TRUTH_PANEL_COLOUR))
                truth_shown = True
            panels.append(figures.Panel(job.label, recon, job.colour))
        return panels, jobs[0].stored.grid, truth_shown

    def _slices(self, dataset: str, instant: int, jobs: list[JobView]) -> str:
        anchor = self.new_id("slices", dataset, instant)
        title = f"Slices: XY at z = {SLICE_Z_UM:g} µm, XZ at y = {SLICE_Y_UM:g} µm"
        shown, note = self._figure_jobs(jobs, instant)
        if not shown:
            return kit.section("slices", anchor, title, kit.note("No stored reconstruction volumes for this instant."), 4)
        panels, grid, truth_shown = self._volume_panels(shown, instant)
        if not truth_shown:
            note += kit.note("No ground truth in this run: the slices show the reconstructions only.")
        image = figures.slices(panels, grid, z_um=SLICE_Z_UM, y_um=SLICE_Y_UM)
        return kit.section("slices", anchor, title, note + kit.image(image, title), 4)

    def _isosurfaces(self, dataset: str, instant: int, jobs: list[JobView]) -> str:
        anchor = self.new_id("isosurfaces", dataset, instant)
        levels = ", ".join(f"{v:g}" for v in figures.ISO_LEVELS)
        title = f"Isosurfaces at {levels} of the normalised intensity"
        shown, note = self._figure_jobs(jobs, instant)
        if not shown:
            return kit.section("isosurfaces", anchor, title, kit.note("No stored reconstruction volumes for this instant."),
                            4)
        panels, grid, truth_shown = self._volume_panels(shown, instant)
        if not truth_shown:
            note += kit.note("No ground truth in this run: the isosurfaces show the reconstructions only.")
        return kit.section("isosurfaces", anchor, title, note + kit.image(figures.isosurfaces(panels, grid), title), 4)

    def _profiles(self, dataset: str, instant: int, jobs: list[JobView]) -> str:
        anchor = self.new_id("profiles", dataset, instant)
        title = "x-profiles through the central beamlet"
        tables = {}
        for job in jobs:
            table = job.stored.table("profiles") if job.ok else None
            if table is not None and "instant" in table:
                table = table[table["instant"] == instant]
            if table is not None and len(table):
                tables[job.key] = table
        shown, note = self._figure_jobs(jobs, instant, lambda j: j.key in tables)
        if not shown:
            return kit.section("profiles", anchor, title, kit.note("No stored profiles (profiles.parquet) for this instant."),
                            4)
        curves, truth, notes = [], None, [note]
        truth_fwhm: dict[float, float] = {}
        for job in shown:
            table = tables[job.key]
            depths = sorted(set(table["z_um"]))
            fwhm = {z: float(job.value(FIGURE_NAMES.fwhm.format(z=z), instant)) for z in depths}
            curves.append(figures.ProfileCurve(job.label, job.colour, table, fwhm))
            if truth is None and "truth" in table and table["truth"].notna().any():
                truth = table
                truth_fwhm = {z: float(job.value(FIGURE_NAMES.fwhm_truth.format(z=z), instant)) for z in depths}
        if truth is None:
            notes.append(kit.note("No ground truth in this run: the true profile and its FWHM are omitted."))
        depths = sorted(set().union(*(set(c.table["z_um"]) for c in curves)))
        image = figures.profiles(curves, truth, truth_fwhm, depths)
        return kit.section("profiles", anchor, title, "".join(notes) + kit.image(image, title), 4)

    # ---------------------------------------------------------- agreement between methods



    # ---------------------------------------------------------- per dataset
    def _convergence(self, dataset: str) -> str:
        title = f"{dataset}: convergence"
        anchor = self.anchor(3, "convergence", title, dataset)
        needed = {"iteration", "wall_s", "instant"}
        histories = {j.key: h for j in self.jobs_of(dataset)
                     if j.ok and (h := j.stored.table("history")) is not None and needed <= set(h)}
        shown, note = self._figure_jobs(self.jobs_of(dataset), None, lambda j: j.key in histories)
        series = [figures.Series(j.label, j.colour, histories[j.key]) for j in shown]
        columns = [c for c in self.columns if c.headline and c.scope != "job"
                   and any(c.name in s.table and s.table[c.name].notna().any() for s in series)]
        with_error = any(figures.diagnostic_column(s.table) for s in series)
        if not columns and not with_error:
            return kit.section("convergence", anchor, title, kit.note(
                "No job stored a history (history.parquet) with a score or a loss or residual."))
        notes = note + ("" if columns else kit.note("No engine scores in the histories (no ground truth): only the "
                                                 "methods' own loss or residual is plotted."))
        caption = ("<p>Top: each method's own diagnostic on its own axis, the relative projection residual "
                   "‖b − Ax‖/‖b‖ (classical methods) and the training loss (neural fields). Below: the headline "
                   "metrics of the iterates each method handed to the engine, scored by the same metric plug-ins, "
                   "with the same normalisation, as the tables (per-pair metrics drawn once). Line style: instant "
                   "(solid t0, dashed t1).</p>")
        image = figures.convergence(series, columns)
        return kit.section("convergence", anchor, title, notes + caption + kit.image(image, title))

    def _velocity(self, dataset: str) -> str:
        """The per-pair columns (velocity errors) and the velocity profiles of the velocity metric's table."""
        title = f"{dataset}: velocity"
        anchor = self.anchor(3, "velocity", title, dataset)
        jobs = [j for j in self.jobs_of(dataset) if j.ok]
        columns = self.scoped("pair", jobs)
        tables = {j.key: t for j in jobs if (t := j.stored.table(FIGURE_NAMES.velocity_table)) is not None and len(t)}
        if not tables and not columns:
            return kit.section("velocity", anchor, title, kit.note(
                "No velocity results: the run has a single instant, no beamlets or no known displacement."))
        parts = [self._column_table(jobs, columns) + (
            "<p>Metrics of the pair of instants; the ground-truth row is the same metric on the true volumes, the "
            "floor that correlation allows on this grid.</p>") if columns else kit.note("No per-pair metric values.")]
        series, truth_volume, analytic = [], None, None
        shown, note = self._figure_jobs(jobs, None, lambda j: j.key in tables)
        parts.append(note)
        for job in shown:
            table = tables[job.key]
            source = table["source"] if "source" in table else pd.Series("recon", index=table.index)
            series.append(figures.Series(job.label, job.colour, table[source == "recon"]))
            if truth_volume is None and (source == "truth").any():
                truth_volume = table[source == "truth"]
            if analytic is None and "true_u_um_s" in table:
                analytic = table[source == "recon"] if (source == "recon").any() else table
        if analytic is None:
            parts.append(kit.note("No true displacement is known for this dataset: the flow's profile is omitted."))
        if truth_volume is None:
            parts.append(kit.note("No ground-truth volumes: the correlation floor (velocity of the true volumes) is "
                               "omitted."))
        if series:
            coordinate, label = self._velocity_axis(dataset, jobs)
            image = figures.velocity(series, truth_volume, analytic, coordinate, label)
            parts.append(kit.image(image, title))
        return kit.section("velocity", anchor, title, "".join(parts))

    def _velocity_axis(self, dataset: str, jobs: list[JobView]) -> tuple[Callable[[np.ndarray], np.ndarray], str]:
        """Wall distance for a wall-bounded (turbulent) dataset, else z/H with H the channel height."""
        params = json_dict(jobs[0].value("dataset_params")) if jobs else {}
        if "wall_z_um" in params:
            wall = float(params["wall_z_um"])
            return (lambda z: z - wall), f"wall distance z − ({wall:g} µm) (µm)"
        height = params.get("channel_height_um")
        if height is None:
            grid = next((j.stored.grid for j in jobs if j.stored.grid is not None), None)
            height = (grid.bounds_um[2][1] - grid.bounds_um[2][0]) if grid is not None else 1800.0
        return (lambda z: z / float(height)), f"z / H (H = {float(height):g} µm)"







    # ---------------------------------------------------------- failures and metadata
    def _failed(self) -> str:
        failed = [j for j in self.jobs if not j.ok]
        anchor = "failed"
        self.toc.append((2, anchor, "Failed jobs"))
        if not failed:
            return kit.section("failed", anchor, "Failed jobs", "<p>None: every job succeeded.</p>", 2)
        items = []
        for job in failed:
            error = next((str(e) for e in job.rows["error"] if isinstance(e, str) and e), "no error message stored")
            trace = job.stored.trace
            details = f"<details><summary>traceback</summary><pre>{kit.escape(trace)}</pre></details>" if trace else ""
            items.append(f"<li><strong>{kit.escape(job.label)}</strong> on {kit.escape(job.dataset)}: "
                         f'<code class="error">{kit.escape(error)}</code>{details}</li>')
        return kit.section("failed", anchor, "Failed jobs", f"<ul>{''.join(items)}</ul>", 2)

    def _warnings(self) -> str:
        """Every metric warning of every job: a metric skipped, with its file and the reason."""
        anchor, title = "warnings", "Metric warnings"
        self.toc.append((2, anchor, title))
        items = [f"<li><strong>{kit.escape(job.label)}</strong> on {kit.escape(job.dataset)}: <code>{kit.escape(w)}</code></li>"
                 for job in self.jobs for w in job.warnings]
        if not items:
            return kit.section("warnings", anchor, title, "<p>None: every metric scored every job.</p>", 2)
        return kit.section("warnings", anchor, title, f"<ul>{''.join(items)}</ul>", 2)

    def _metadata(self) -> str:
        anchor = "metadata"
        self.toc.append((2, anchor, "Run metadata"))
        pairs = [("run id", self.run_dir.name), ("created", self.manifest.get("created", "")),
                 ("results schema", self.manifest.get("schema_version", ""))]
        varying = []
        for column in META_COLUMNS:
            if column not in self.table:
                continue
            values = list(dict.fromkeys(str(v) for v in self.table[column].dropna()))
            if len(values) == 1:
                pairs.append((column, values[0]))
            elif values:
                pairs.append((column, "varies by job (see the job table)"))
                varying.append(column)
        summary = kit.table(["item", "value"], [("", [kit.Cell(kit.escape(k), ("text",)), kit.Cell(kit.escape(v), ("text",))]) for k, v in pairs])
        headers = ["job", "method", "dataset", "status", "parameters", *varying, "job key"]
        rows = []
        for job in self.jobs:
            cells = [kit.Cell(_swatch(job), ("text",)), kit.Cell(kit.escape(job.method), ("text",)), kit.Cell(kit.escape(job.dataset), ("text",)),
                     kit.Cell(kit.escape(job.value("status")), ("text",)), kit.Cell(f"<code>{kit.escape(job.param_text('params'))}</code>",
                                                                   ("text",))]
            cells += [kit.Cell(kit.escape(job.value(c)), ("text",)) for c in varying]
            cells.append(kit.Cell(f"<code>{kit.escape(job.key)}</code>", ("text",)))
            rows.append(("" if job.ok else "failed", cells))
        inputs = json.dumps(self.manifest.get("inputs", {}), indent=2, sort_keys=True, default=str)
        body = (summary + kit.table(headers, rows)
                + f"<details><summary>run inputs (run.json)</summary><pre>{kit.escape(inputs)}</pre></details>")
        return kit.section("metadata", anchor, "Run metadata", body, 2)


# ------------------------------------------------------------------ entry points
def default_report_path(run_dir: Path) -> Path:
    """``<results>/reports/<run-id>/index.html``, ``<results>`` being the folder that holds the run folder
    (what ``run --out`` or ``report --results`` named); ``$FIMIC_BENCH_REPORTS/<run-id>/index.html`` when that
    is set (:data:`REPORTS_ROOT`)."""
    run_dir = Path(run_dir)
    root = REPORTS_ROOT if REPORTS_ROOT is not None else run_dir.parent / REPORTS_FOLDER
    return root / run_dir.name / "index.html"


def write_report(run_dir: Path, out: Path | None = None, *, progress: bool = False,
                 extra_sections: Sequence[tuple[str, str]] = ()) -> Path:
    """Write the HTML report of the run folder ``run_dir`` to ``out`` (default :func:`default_report_path`).

    ``extra_sections`` are (title, HTML body) pairs rendered, in order, as
    sections after the leaderboard and listed in the contents; the title is
    escaped, the body is inserted as it is (escape any text in it; the page's
    Content-Security-Policy still forbids scripts and outside resources). The
    file is written atomically; returns its path. Raises :class:`BenchError`
    when ``run_dir`` is not a results folder.
    """
    report = Report.load(Path(run_dir), progress=progress)
    page = report.html(extra_sections)
    path = Path(out) if out is not None else default_report_path(run_dir)
    atomic_write(path, lambda p: p.write_text(page, encoding="utf-8"))
    return path


def cli_report(run: str, *, results_root: Path, out: Path | None, progress: bool = True) -> int:
    """``python -m bench report [RUN_ID|latest] [--results DIR] [--out PATH]``: write it, print path and size."""
    run_dir = find_run(run, results_root)
    path = write_report(run_dir, out, progress=progress)
    for line in StoredRun.open(run_dir).missing_artifacts():
        print(f"warning: {line}: left out of the report; run the run's command again to restore it (from the job "
              f"cache, or computed anew)", file=sys.stderr)
    print(f"report: {path} ({path.stat().st_size / 1024:.0f} KiB)")
    return 0
