"""Self-contained HTML report of a run or a sweep: ``python -m bench report [RUN_ID|latest]``.

One HTML file per results folder (:mod:`bench.results`), readable offline:
inline CSS, no script, every figure a PNG embedded as a ``data:`` URI, a
Content-Security-Policy that forbids any other resource, and every name,
parameter and error text escaped. The page opens with

* the leaderboard (:mod:`bench.leaderboard`): method × dataset with the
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
:mod:`bench.columns`): per-instant tables the ``instant`` columns, velocity
tables the ``pair`` ones, cost tables the ``job`` ones; only the figures that
need one particular quantity name it, in :data:`FIGURE_NAMES`.

The page goes to ``<results>/reports/<run-id>/index.html`` beside the run
folder (:func:`default_report_path`). Volumes come from
``artifacts/<job>/volumes.npz`` (≤ 64³) and are shown after the run's
intensity normalisation (:mod:`bench.normalise`), so that [0, 1] is a
common colour scale. Every method has one colour
(:func:`bench.report_figures.method_colour`) in every figure.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from bench import leaderboard
from bench import report_figures as figures
from bench.columns import Column
from bench.errors import BenchError
from bench.geometry import FIMicGeometry, parse_views
from bench.normalise import NORMALISATIONS, normalise_pair
from bench.problem import EvalGrid
from bench.profiles import PROFILE_NORMALISATION
from bench.results import MANIFEST, ResultStore, atomic_write, has_jobs, read_results

REPORTS_ROOT: Path | None = Path(value) if (value := os.environ.get("FIMIC_BENCH_REPORTS")) else None
"""Where reports go when set: ``$FIMIC_BENCH_REPORTS/<run-id>/index.html``; unset, beside the run in its results
folder (:func:`default_report_path`)."""
REPORTS_FOLDER = "reports"  # <results>/reports/<run-id>/index.html
TRUTH_METHOD = "truth"  # the method (and reference) name of the ground truth in the agreement files
SLICE_Z_UM = 0.0  # XY slice depth
SLICE_Y_UM = 250.0  # XZ slice position: through the upper row of beamlets
MAX_FIGURE_JOBS = 8  # volume, profile, convergence and velocity figures: at most this many jobs (the best)
META_COLUMNS = ("profile", "views", "binning", "normalisation", "device", "threads", "threading_layer", "machine",
                "git_commit")
LOAD_COLUMNS = ("load_before", "load_after")  # 1-minute load average at a job's start and end (bench.resources)
CORES = re.compile(r"\b(\d+) CPUs\b")  # the core count in a row's machine description (bench.resources.machine)
TRUTH_PREFIX = "truth_"  # a declared column truth_<name> is <name> computed on the ground truth: a table row
SCOPE_ORDER = ("instant", "pair", "job")  # leaderboard columns: quality per instant, per pair, then cost


@dataclass(frozen=True)
class FigureNames:
    """The only result names this module knows: what particular figures plot. Every table renders the
    declared columns instead; a name the run does not declare (or store) drops that part with a note."""

    wall_time: str = "wall_s"
    """x axis of the time-against-quality figure and the study's time bars (an engine column)."""
    quality: tuple[str, ...] = ("velocity_rms_pct", "mask_nrmse")
    """Its panels: the velocity error and the NRMSE inside the beamlet mask (metrics/velocity.py,
    metrics/beamlet_mask.py)."""
    fwhm: str = "fwhm_um_z{z:g}"
    fwhm_truth: str = "fwhm_truth_um_z{z:g}"
    """The FWHM per profile depth z (µm) of the reconstruction and of the truth (metrics/fwhm.py), shown in
    the profile legend."""
    velocity_table: str = "velocity"
    """The artifact table of the velocity metric (``<metric name>.parquet``): the velocity profiles."""
    agreement: str = "agreement.csv"
    agreement_columns: tuple[str, ...] = ("dataset", "instant", "method", "reference", "ssim", "nrmse")
    agreement_scores: tuple[Column, ...] = (
        Column("ssim", "SSIM against the reference", better="higher", digits=".4f"),
        Column("nrmse", "NRMSE against the reference", better="lower", digits=".4g"),
        Column("velocity_diff_pct", "velocity difference from the reference", "% of its max |u|", "lower",
               digits=".3g"))
    """``<run_dir>/agreement.csv`` (bench/agreement.py): each method's volume scored against a reference
    method's volume (or the truth, reference ``truth``) per instant, what a recording without ground truth
    allows; the scores and how to read them (a score the file lacks is left out)."""
    recovered_velocity: str = "recovered_velocity.csv"
    recovered_velocity_columns: tuple[str, ...] = ("dataset", "method", "pair", "beamlet", "z_um", "u_um_s",
                                                   "v_um_s", "valid")
    """``<run_dir>/recovered_velocity.csv`` (bench/recovered_velocity.py): the velocity (µm/s) each method's
    own volumes show along the beamlets it found, per pair of instants and depth z (µm)."""


FIGURE_NAMES = FigureNames()


def _finite(value: Any) -> bool:
    try:
        return math.isfinite(float(value))
    except (TypeError, ValueError):
        return False


# ------------------------------------------------------------------ the jobs of a run
@dataclass
class JobView:
    """One stored job: its rows (one per instant), label, colour and artifact folder."""

    key: str
    method: str
    dataset: str
    rows: pd.DataFrame
    folder: Path
    labels: dict[str, Any]
    label: str = ""
    colour: str = "C0"

    @property
    def ok(self) -> bool:
        return bool((self.rows["status"] == "ok").all())

    @property
    def baseline(self) -> bool:
        """A trivial baseline method (``Method.baseline``): the floor, never the best."""
        return "baseline" in self.rows and bool(self.rows["baseline"].iloc[0])

    @property
    def load(self) -> float:
        """The larger 1-minute load average of the machine before and after the job; NaN when not recorded."""
        return max((float(v) for c in LOAD_COLUMNS if _finite(v := self.value(c))), default=math.nan)

    @property
    def cores(self) -> int:
        """The core count of the job's ``machine`` text, else of the machine writing the report."""
        found = CORES.search(str(self.value("machine")))
        return int(found.group(1)) if found else os.cpu_count() or 1

    @property
    def busy(self) -> str:
        """``machine busy: load L on N cores`` when :attr:`load` exceeds :attr:`cores` (the job's timings are
        doubtful), else ""."""
        return f"machine busy: load {self.load:.1f} on {self.cores} cores" if self.load > self.cores else ""

    @property
    def warnings(self) -> list[str]:
        """The job's distinct metric warnings (a metric skipped, with its file and reason)."""
        text = self.value("metric_warnings")
        return list(dict.fromkeys(text.splitlines())) if isinstance(text, str) else []

    def value(self, column: str, instant: int | None = None) -> Any:
        """The job's ``column`` at ``instant`` (None: the first finite value of any instant)."""
        if column not in self.rows:
            return math.nan
        rows = self.rows if instant is None else self.rows[self.rows["instant"] == instant]
        values = rows[column].tolist()
        return next((v for v in values if _finite(v)), values[0] if values else math.nan)

    def param_text(self, column: str) -> str:
        """``key=value, …`` of a JSON parameter column (``params`` or ``dataset_params``)."""
        return ", ".join(f"{k}={v}" for k, v in _json(self.value(column)).items())

    @cached_property
    def volumes(self) -> dict[str, np.ndarray] | None:
        path = self.folder / "volumes.npz"
        if not path.exists():
            return None
        with np.load(path) as saved:
            return {name: saved[name] for name in saved.files}

    @property
    def grid(self) -> EvalGrid | None:
        v = self.volumes
        if v is None or ("recon" not in v and "truth" not in v):
            return None
        shape = (v["recon"] if "recon" in v else v["truth"]).shape[1:]
        return EvalGrid(tuple(shape), tuple(tuple(b) for b in v["bounds_um"]))

    def volume(self, name: str, instant: int) -> np.ndarray | None:
        """``recon`` or ``truth`` at ``instant`` as float32 (peak 1 over the job), None if not stored."""
        v = self.volumes
        if v is None or name not in v or instant >= len(v[name]):
            return None
        return v[name][instant].astype(np.float32)

    def table(self, name: str) -> pd.DataFrame | None:
        """Artifact ``<name>.parquet`` (history, profiles, velocity), None when absent."""
        path = self.folder / f"{name}.parquet"
        return pd.read_parquet(path) if path.exists() else None

    @property
    def trace(self) -> str:
        path = self.folder / "error.txt"
        return path.read_text(errors="replace") if path.exists() else ""


def _json(text: Any) -> dict[str, Any]:
    if not isinstance(text, str) or not text:
        return {}
    try:
        value = json.loads(text)
    except ValueError:
        return {}
    return value if isinstance(value, dict) else {}


def _job_label(method: str, labels: dict[str, Any]) -> str:
    """``hash[levels=12,features=2]`` from the swept values (a study key's own plug-in prefix dropped)."""
    if not labels:
        return method
    parts = [f"{k.removeprefix(method + '.')}={v}" for k, v in labels.items()]
    return f"{method}[{','.join(parts)}]"


def _view_count(views: Any) -> int | None:
    """The number of views of a view subset (``"9,10,11"``: 3; ``"all"``: every used lens), None when the
    text is no view list."""
    try:
        parsed = parse_views(str(views))
    except BenchError:
        return None
    return len(FIMicGeometry.default().view_numbers) if parsed is None else len(parsed)


def _value_order(key: str) -> Callable[[Any], tuple]:
    """Sort key of a swept value: numbers by value, view subsets by their number of views, text by text."""

    def order(value: Any) -> tuple:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return (0, float(value), "")
        if key == "views" and isinstance(value, str) and (count := _view_count(value)) is not None:
            return (1, float(count), value)
        return (2, 0.0, str(value))

    return order


def load_jobs(run_dir: Path, table: pd.DataFrame) -> list[JobView]:
    """The run's jobs, ordered by method and swept values, each with a unique label and its method's colour
    (a shade of it per label when a method has several)."""
    jobs = []
    for key, rows in table.groupby("job_key", sort=False):
        first = rows.iloc[0]
        labels = _json(first.get("study_labels"))
        jobs.append(JobView(str(key), str(first["method"]), str(first["dataset"]),
                            rows.sort_values("instant").reset_index(drop=True),
                            run_dir / "artifacts" / str(key), labels))

    def order(job: JobView) -> tuple:
        return (job.dataset, job.method, *(_value_order(k)(v) for k, v in job.labels.items()), job.key)

    jobs.sort(key=order)
    seen: dict[tuple[str, str], int] = {}
    for job in jobs:
        job.label = _job_label(job.method, job.labels)
        count = seen.get((job.dataset, job.label), 0)
        seen[(job.dataset, job.label)] = count + 1
        if count:
            job.label += f" #{count + 1}"
    variants: dict[str, list[str]] = {}
    for job in jobs:
        variants.setdefault(job.method, [])
        if job.label not in variants[job.method]:
            variants[job.method].append(job.label)
    for job in jobs:
        labels = variants[job.method]
        job.colour = figures.variant_colour(figures.method_colour(job.method), labels.index(job.label), len(labels))
    return jobs


# ------------------------------------------------------------------ finding a run
def _modified(run_dir: Path) -> float:
    """Latest modification time of a run folder, its manifest and its result table."""
    paths = [run_dir, run_dir / MANIFEST, run_dir / "results.parquet"]
    return max(p.stat().st_mtime for p in paths if p.exists())


def list_runs(results_root: Path) -> list[Path]:
    """Run folders (with a manifest and at least one stored job) under ``results_root``, oldest first."""
    root = Path(results_root)
    runs = [p for p in root.iterdir() if (p / MANIFEST).is_file() and has_jobs(p)] if root.is_dir() else []
    return sorted(runs, key=_modified)


def find_run(run: str, results_root: Path) -> Path:
    """The folder of run ``run``: a run id under ``results_root``, ``latest``, or a run folder's path.

    Raises :class:`BenchError` listing the runs that exist when there is no such run.
    """
    runs = list_runs(results_root)
    if run == "latest":
        if not runs:
            raise BenchError(f"no runs in {results_root}: run 'python -m bench run' first or give --results DIR")
        return runs[-1]
    for candidate in (Path(results_root) / run, Path(run)):
        if (candidate / MANIFEST).is_file():
            return candidate
    names = ", ".join(p.name for p in reversed(runs)) or "none"
    raise BenchError(f"no run {run!r} in {results_root}; runs there (newest first): {names}; or use 'latest'")


# ------------------------------------------------------------------ HTML pieces
CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;margin:0 auto;max-width:1400px;padding:1em 2em;
color:#222;background:#fff;line-height:1.4}
h1{font-size:1.6em;margin-bottom:.2em}h2{border-bottom:2px solid #ccd;padding-bottom:.2em;margin-top:2em}
h3{margin-top:1.6em}h4{margin:1.2em 0 .4em}
table{border-collapse:collapse;margin:.5em 0 1em;font-size:.85em}
th,td{border:1px solid #ccd;padding:.25em .55em;text-align:right;vertical-align:top}
th{background:#eef;text-align:center}td.text,th.text{text-align:left}
td.best{font-weight:bold;background:#e3f5e1}tr.truth td{color:#555;font-style:italic}
tr.failed td{color:#a00}tr.baseline td{background:#f3f3f5;color:#555}
td.floor{background:#fde0dc}td.busy{color:#777;font-style:italic;white-space:nowrap}
.flag{color:#b00;font-weight:bold;margin-left:.25em}
.tag{font-size:.8em;color:#666;margin-left:.3em}
.note{background:#fff8e0;border-left:4px solid #e0b000;padding:.4em .8em;margin:.6em 0}
img{max-width:100%;height:auto;display:block;margin:.4em 0}
code,pre{font-family:ui-monospace,Menlo,Consolas,monospace;font-size:.85em}
pre{background:#f6f6f8;padding:.6em;overflow-x:auto;white-space:pre-wrap}
nav ul{columns:3;font-size:.9em}.job{white-space:nowrap}.swatch{display:inline-block;width:.9em;height:.9em;margin-right:.3em;
vertical-align:middle;border-radius:2px}
"""
CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _slug(*parts: Any) -> str:
    text = "-".join(str(p) for p in parts)
    return re.sub(r"[^A-Za-z0-9_-]+", "-", text).strip("-") or "section"


def _note(text: str) -> str:
    return f'<p class="note">{_e(text)}</p>'


def _image(data: bytes, alt: str) -> str:
    encoded = base64.b64encode(data).decode("ascii")
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{encoded}">'


def _coloured(label: str, colour: str) -> str:
    """``label`` (escaped) after a square of ``colour``."""
    return f'<span class="job"><span class="swatch" style="background:{_e(colour)}"></span>{_e(label)}</span>'


def _swatch(job: JobView) -> str:
    """The job's label after a square of its colour, tagged when it is a baseline."""
    tag = '<span class="tag">(baseline)</span>' if job.baseline else ""
    return _coloured(job.label, job.colour) + tag


def _method_colour(method: str) -> str:
    """A method's colour (:func:`bench.report_figures.method_colour`); the truth's for ``truth``, the name
    the agreement files give the exact volumes and velocity."""
    return figures.TRUTH_COLOUR if method == TRUTH_METHOD else figures.method_colour(method)


def _read_csv(path: Path, columns: Sequence[str]) -> tuple[pd.DataFrame | None, str]:
    """The CSV file at ``path`` and "" when it holds ``columns``; (None, "") when it does not exist, (None, a
    note) when it cannot be read or lacks a column."""
    if not path.exists():
        return None, ""
    try:
        frame = pd.read_csv(path)
    except (OSError, ValueError) as error:
        return None, _note(f"{path.name} cannot be read ({error}): it is left out.")
    missing = [c for c in columns if c not in frame]
    if missing:
        return None, _note(f"{path.name} has no column {', '.join(missing)}: it is left out.")
    return frame, ""


@dataclass
class Cell:
    """A table cell: escaped HTML content and CSS classes."""

    content: str
    classes: tuple[str, ...] = ()

    def html(self) -> str:
        cls = f' class="{" ".join(self.classes)}"' if self.classes else ""
        return f"<td{cls}>{self.content}</td>"


def _table(headers: Sequence[str], rows: Iterable[tuple[str, Sequence[Cell]]]) -> str:
    """An HTML table; ``rows`` are (row class, cells); headers are plain text."""
    head = "".join(f"<th>{_e(h)}</th>" for h in headers)
    lines = []
    for cls, cells in rows:
        attribute = f' class="{cls}"' if cls else ""
        lines.append(f"<tr{attribute}>{''.join(c.html() for c in cells)}</tr>")
    body = "".join(lines)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _best_index(values: Sequence[Any], column: Column, eligible: Sequence[bool] | None = None) -> set[int]:
    """Positions of the best finite value(s) of ``column`` (its ``better`` direction) among the eligible
    ones (default: all); none when fewer than two compete or the column has no direction."""
    scores = [(float(v), i) for i, v in enumerate(values)
              if _finite(v) and (eligible is None or eligible[i])]
    if column.better == "none" or len(scores) < 2:
        return set()
    top = max(scores)[0] if column.better == "higher" else min(scores)[0]
    return {i for v, i in scores if v == top}


def _timing(column: Column) -> bool:
    """A timing a busy machine makes doubtful: a per-job column in seconds with a better direction (wall and
    CPU time, the times to quality; not the uncharged scoring time)."""
    return column.scope == "job" and column.unit == "s" and column.better != "none"


def _value_cell(job: JobView, column: Column, text: str, classes: Sequence[str]) -> Cell:
    """The cell of ``job``'s value ``text`` (HTML) of ``column``: a timing of a job on a busy machine is
    prefixed ≈, grey and italic, the load in its tooltip."""
    busy = job.busy if _timing(column) else ""
    if busy:
        return Cell(f'<span title="{_e(busy)}">≈ {text}</span>', (*classes, "busy"))
    return Cell(text, tuple(classes))


def _time_label(t_s: float) -> str:
    """An instant in s, ms or µs, whichever keeps it readable (0.1 s; 8.4 µs, not 8.40116e-06 s)."""
    if t_s == 0 or abs(t_s) >= 0.1:
        return f"{t_s:g} s"
    if abs(t_s) >= 1e-4:
        return f"{t_s * 1e3:.3g} ms"
    return f"{t_s * 1e6:.3g} µs"


def _section(kind: str, anchor: str, title: str, body: str, level: int = 3) -> str:
    return f'<section class="{kind}" id="{anchor}"><h{level}>{_e(title)}</h{level}>{body}</section>'


# ------------------------------------------------------------------ the report
@dataclass
class Report:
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
        run_dir = Path(run_dir)
        table = read_results(run_dir)
        manifest = json.loads((run_dir / MANIFEST).read_text())
        jobs = load_jobs(run_dir, table) if len(table) else []
        return cls(run_dir, manifest, table, jobs, ResultStore(run_dir).read_columns(), progress)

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
        recon, truth = job.volume("recon", instant), job.volume("truth", instant)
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
        found = [c for c in self.columns if c.scope == scope and any(_finite(j.value(c.name, instant)) for j in jobs)]
        return sorted(found, key=lambda c: not c.headline)

    @cached_property
    def ranking(self) -> Column | None:
        """The first headline per-instant column with a direction: picks the jobs the volume figures show."""
        return next((c for c in self.columns if c.headline and c.scope == "instant" and c.better != "none"), None)

    def _id(self, kind: str, *parts: Any) -> str:
        """A unique element id: the slug of ``kind`` and ``parts`` and a running number."""
        self.ids += 1
        return _slug(kind, *parts, self.ids)

    def _anchor(self, level: int, kind: str, title: str, *parts: Any) -> str:
        """A unique id for a section listed in the table of contents."""
        anchor = self._id(kind, *parts)
        self.toc.append((level, anchor, title))
        return anchor

    # ---------------------------------------------------------- page
    def html(self, extra_sections: Sequence[tuple[str, str]] = ()) -> str:
        """The page: header, leaderboard, contents, agreement between methods, the ``extra_sections`` (title,
        HTML body), study, datasets, failures, warnings, metadata."""
        head = [self._header(), self._leaderboard()]
        body = [self._agreement()]
        for title, section_body in extra_sections:
            body.append(_section("extra", self._anchor(2, "extra", title), title, section_body, 2))
        work = [(d, i, t) for d in self.datasets() for i, t in self.instants(d)]
        with tqdm(total=len(work) + len(self.datasets()), desc="report", unit="section",
                  disable=not self.progress, leave=False) as bar:
            if self.study:
                body.append(self._study())
            for dataset in self.datasets():
                anchor = self._anchor(2, "dataset", f"Dataset {dataset}", dataset)
                parts = [f'<section class="dataset" id="{anchor}"><h2>{_e("Dataset " + dataset)}</h2>',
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
        toc = "".join(f'<li style="margin-left:{(level - 2) * 1.2}em"><a href="#{a}">{_e(t)}</a></li>'
                      for level, a, t in self.toc)
        title = f"FIMic-Bench report: {self.run_dir.name}"
        return (
            "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f'<meta http-equiv="Content-Security-Policy" content="{CSP}">'
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{_e(title)}</title><style>{CSS}</style></head><body>"
            f"{''.join(head)}<nav><h2>Contents</h2><ul>{toc}</ul></nav>{''.join(body)}</body></html>\n"
        )

    def _header(self) -> str:
        n_failed = sum(not job.ok for job in self.jobs)
        study = self.study
        lines = [f"<h1>{_e('FIMic-Bench report: ' + self.run_dir.name)}</h1>"]
        if study:
            lines.append(f"<p><strong>{_e('Study: ' + str(study.get('title', study.get('name', ''))))}</strong></p>")
        created = self.manifest.get("created", "unknown")
        lines.append(
            f"<p>{_e(len(self.jobs))} job(s) on {_e(len(self.datasets()))} dataset(s), {_e(n_failed)} failed; "
            f"run created {_e(created)}; volumes shown after the <code>{_e(self.normalisation)}</code> "
            "intensity normalisation.</p>"
        )
        return "".join(lines)

    def _dataset_params(self, dataset: str) -> str:
        texts = sorted({job.param_text("dataset_params") for job in self.jobs_of(dataset)})
        return "".join(f"<p>Dataset parameters: <code>{_e(t or 'defaults')}</code></p>" for t in texts)

    # ---------------------------------------------------------- leaderboard
    def _leaderboard(self) -> str:
        """Method × dataset with the headline columns, best and floor marked, and the time-quality figure."""
        title = "Leaderboard"
        anchor = self._anchor(2, "leaderboard", title)
        if not self.jobs:
            return _section("leaderboard", anchor, title, _note(
                "This run has no finished jobs yet: run it (again) to fill the report."), 2)
        labels = {j.key: j.label for j in self.jobs}
        board = leaderboard.build(self.table.assign(method=self.table["job_key"].map(labels)), self.columns)
        ordered = sorted(board.columns, key=lambda c: SCOPE_ORDER.index(c.scope))
        shown = [c for c in ordered if board.frame[c.name].notna().any()]
        omitted = [c.heading for c in ordered if c not in shown]
        by_label = {(j.dataset, j.label): j for j in self.jobs}
        order = {key: k for k, key in enumerate(by_label)}  # the jobs' order: swept values by value
        records = sorted(board.frame.to_dict("records"),
                         key=lambda r: (r["dataset"], r["baseline"], order[(r["dataset"], r["method"])]))
        rows = []
        for row in records:
            dataset, label = row["dataset"], row["method"]
            flagged = {c.name for c in board.below_floor(dataset, label)}
            cells = [Cell(_e(dataset), ("text",)), Cell(_swatch(by_label[(dataset, label)]), ("text",))]
            for column in shown:
                text, classes = _e(column.text(row[column.name])), []
                if board.best(dataset, column) == label:
                    classes.append("best")
                if column.name in flagged:
                    classes.append("floor")
                    text += '<span class="flag" title="not better than the best baseline">!</span>'
                cells.append(_value_cell(by_label[(dataset, label)], column, text, classes))
            rows.append(("baseline" if row["baseline"] else "", cells))
        parts = [_table(["dataset", "method", *(c.heading for c in shown)], rows) if rows else
                 _note("No job succeeded: the leaderboard is empty.")]
        parts.append(
            "<p>Per dataset: the best real method per column in <strong>bold green</strong>; grey rows marked "
            "(baseline) are trivial reconstructions, the floor; a red cell with "
            '<span class="flag">!</span> marks a real method worse than the best baseline of its '
            "dataset on that column. Per-instant columns are taken at the job's worst instant; time and memory "
            "are per job.</p>")
        if omitted:
            parts.append(_note(f"Undefined for every job of this run, so not shown: {', '.join(omitted)}."))
        n_failed = sum(not j.ok for j in self.jobs)
        n_warnings = sum(len(j.warnings) for j in self.jobs)
        if n_failed or n_warnings:
            parts.append(f'<p>{n_failed} job(s) failed and are not ranked (<a href="#failed">failed jobs</a>); '
                         f'{n_warnings} metric warning(s) (<a href="#warnings">metric warnings</a>).</p>')
        busy = [j for j in self.jobs if j.busy]
        if busy:
            parts.append(_note(
                f"{len(busy)} of {len(self.jobs)} job(s) ran on a busy machine (1-minute load average before or after "
                f"the job above its core count, up to {max(j.load for j in busy):.1f}): their timings, marked ≈ in "
                "grey italics (the load in the tooltip), are doubtful."))
        parts.append(self._time_quality(records, board, by_label))
        return _section("leaderboard", anchor, title, "".join(parts), 2)

    def _time_quality(self, records: list[dict[str, Any]], board: leaderboard.Leaderboard,
                      by_label: dict[tuple[str, str], JobView]) -> str:
        """Wall time against the :data:`FIGURE_NAMES` quality columns, one point per leaderboard row."""
        title = "Time against quality"
        anchor = self._anchor(3, "timequality", title)
        names = set(board.frame.columns)
        time_column = self.declared(FIGURE_NAMES.wall_time)
        quality = [c for n in FIGURE_NAMES.quality
                   if (c := self.declared(n)) is not None and n in names and board.frame[n].notna().any()]
        if time_column is None or time_column.name not in names or not quality:
            return _section("timequality", anchor, title, _note(
                f"The run does not record {', '.join((FIGURE_NAMES.wall_time, *FIGURE_NAMES.quality))} as "
                "headline columns with values: the time-against-quality figure is omitted."))
        points = [figures.Point(row["method"], row["dataset"], by_label[(row["dataset"], row["method"])].colour,
                                bool(row["baseline"]), float(row[time_column.name]),
                                {c.name: float(row[c.name]) for c in quality})
                  for row in records]
        alt = f"Time against quality: {time_column.label} against " + " and ".join(c.label for c in quality)
        caption = ("<p>One point per method and dataset (values of the leaderboard): colour per method, marker per "
                   "dataset, hollow markers for the baselines. Down and to the left is better; a job without a "
                   "value (e.g. every slice rejected) has no point in that panel.</p>")
        image = figures.time_quality(points, time_column, quality)
        return _section("timequality", anchor, title, _image(image, alt) + caption)

    def _column_table(self, jobs: list[JobView], columns: list[Column], instant: int | None = None) -> str:
        """One row per job, one column per declared column, the best real job's value in bold; a column
        ``truth_<name>`` declared beside ``<name>`` is shown as the ground-truth row instead."""
        names = {c.name for c in columns}
        shown = [c for c in columns if not (c.name.startswith(TRUTH_PREFIX) and c.name[len(TRUTH_PREFIX):] in names)]
        rows = []
        if any(TRUTH_PREFIX + c.name in names for c in shown):
            cells = [Cell("ground truth", ("text",)), Cell("", ("text",))]
            for c in shown:
                known = [v for j in jobs if _finite(v := j.value(TRUTH_PREFIX + c.name, instant))]
                cells.append(Cell(_e(c.text(known[0] if known else None)) if TRUTH_PREFIX + c.name in names else ""))
            rows.append(("truth", cells))
        real = [j.ok and not j.baseline for j in jobs]
        values = {c.name: [j.value(c.name, instant) for j in jobs] for c in shown}
        best = {c.name: _best_index(values[c.name], c, real) for c in shown}
        for k, job in enumerate(jobs):
            status = "ok" if job.ok else '<a href="#failed">failed</a>'
            cells = [Cell(_swatch(job), ("text",)), Cell(status, ("text",))]
            cells += [_value_cell(job, c, _e(c.text(values[c.name][k])), ("best",) if k in best[c.name] else ())
                      for c in shown]
            rows.append(("failed" if not job.ok else "baseline" if job.baseline else "", cells))
        return _table(["job", "status", *(c.heading for c in shown)], rows)

    def _cost(self, dataset: str) -> str:
        """The per-job columns (time, memory, iterations) of the dataset's jobs."""
        title = f"{dataset}: cost"
        anchor = self._anchor(3, "cost", title, dataset)
        jobs = self.jobs_of(dataset)
        columns = self.scoped("job", jobs)
        if not columns:
            return _section("cost", anchor, title, _note("No per-job columns (time, memory) were declared."))
        caption = "<p>Per job, all instants together; the best value of a real method in bold.</p>"
        return _section("cost", anchor, title, self._column_table(jobs, columns) + caption)

    def _instant(self, dataset: str, instant: int, t_s: float) -> str:
        title = f"{dataset}, instant t{instant} = {_time_label(t_s)}"
        anchor = self._anchor(3, "instant", title, dataset, instant)
        jobs = self.jobs_of(dataset)
        return (f'<section class="instant" id="{anchor}"><h3>{_e(title)}</h3>'
                f"{self._metrics(dataset, instant, jobs)}{self._slices(dataset, instant, jobs)}"
                f"{self._profiles(dataset, instant, jobs)}{self._isosurfaces(dataset, instant, jobs)}</section>")

    def _metrics(self, dataset: str, instant: int, jobs: list[JobView]) -> str:
        anchor = self._id("metrics", dataset, instant)
        columns = self.scoped("instant", jobs, instant)
        if not columns:
            return _section("metrics", anchor, "Metrics", _note(
                "No per-instant metrics: this run has no ground truth (or no job succeeded), so the metrics that "
                "compare with it are omitted."), 4)
        caption = ("<p>Every per-instant column the metrics declare, headline columns first; the best value of a "
                   "real method in bold (not for columns without a better direction, such as a width to compare "
                   "with the truth's); baselines in grey.</p>")
        return _section("metrics", anchor, "Metrics", self._column_table(jobs, columns, instant) + caption, 4)

    def _figure_jobs(self, jobs: list[JobView], instant: int | None,
                     stored: Callable[[JobView], bool] | None = None) -> tuple[list[JobView], str]:
        """The successful jobs with what a figure draws (default: a stored reconstruction at ``instant``), at
        most :data:`MAX_FIGURE_JOBS` (ranked by :attr:`ranking` at ``instant``, None: at its first instant
        with a value; shown in the jobs' order), and a note."""
        has = stored or (lambda j: j.volume("recon", instant) is not None)
        candidates = [j for j in jobs if j.ok and has(j)]
        column = self.ranking
        if len(candidates) <= MAX_FIGURE_JOBS or column is None:
            return candidates[:MAX_FIGURE_JOBS], ""
        sign = -1.0 if column.better == "higher" else 1.0
        ranked = sorted(candidates, key=lambda j: sign * float(v) if _finite(v := j.value(column.name, instant))
                        else math.inf)
        chosen = set(id(j) for j in ranked[:MAX_FIGURE_JOBS])
        note = _note(f"{len(candidates)} jobs have data for this figure; it shows the {MAX_FIGURE_JOBS} with the "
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
        return panels, jobs[0].grid, truth_shown

    def _slices(self, dataset: str, instant: int, jobs: list[JobView]) -> str:
        anchor = self._id("slices", dataset, instant)
        title = f"Slices: XY at z = {SLICE_Z_UM:g} µm, XZ at y = {SLICE_Y_UM:g} µm"
        shown, note = self._figure_jobs(jobs, instant)
        if not shown:
            return _section("slices", anchor, title, _note("No stored reconstruction volumes for this instant."), 4)
        panels, grid, truth_shown = self._volume_panels(shown, instant)
        if not truth_shown:
            note += _note("No ground truth in this run: the slices show the reconstructions only.")
        image = figures.slices(panels, grid, z_um=SLICE_Z_UM, y_um=SLICE_Y_UM)
        return _section("slices", anchor, title, note + _image(image, title), 4)

    def _isosurfaces(self, dataset: str, instant: int, jobs: list[JobView]) -> str:
        anchor = self._id("isosurfaces", dataset, instant)
        levels = ", ".join(f"{v:g}" for v in figures.ISO_LEVELS)
        title = f"Isosurfaces at {levels} of the normalised intensity"
        shown, note = self._figure_jobs(jobs, instant)
        if not shown:
            return _section("isosurfaces", anchor, title, _note("No stored reconstruction volumes for this instant."),
                            4)
        panels, grid, truth_shown = self._volume_panels(shown, instant)
        if not truth_shown:
            note += _note("No ground truth in this run: the isosurfaces show the reconstructions only.")
        return _section("isosurfaces", anchor, title, note + _image(figures.isosurfaces(panels, grid), title), 4)

    def _profiles(self, dataset: str, instant: int, jobs: list[JobView]) -> str:
        anchor = self._id("profiles", dataset, instant)
        title = "x-profiles through the central beamlet"
        tables = {}
        for job in jobs:
            table = job.table("profiles") if job.ok else None
            if table is not None and "instant" in table:
                table = table[table["instant"] == instant]
            if table is not None and len(table):
                tables[job.key] = table
        shown, note = self._figure_jobs(jobs, instant, lambda j: j.key in tables)
        if not shown:
            return _section("profiles", anchor, title, _note("No stored profiles (profiles.parquet) for this instant."),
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
            notes.append(_note("No ground truth in this run: the true profile and its FWHM are omitted."))
        depths = sorted(set().union(*(set(c.table["z_um"]) for c in curves)))
        image = figures.profiles(curves, truth, truth_fwhm, depths)
        return _section("profiles", anchor, title, "".join(notes) + _image(image, title), 4)

    # ---------------------------------------------------------- agreement between methods
    def _agreement(self) -> str:
        """Methods against each other, where no ground truth is needed: per dataset the worst-instant scores
        of :data:`FIGURE_NAMES` ``agreement`` (method × reference) and the velocity u(z) each method's volumes
        show (``recovered_velocity``); "" when the run has neither file."""
        scores, score_note = _read_csv(self.run_dir / FIGURE_NAMES.agreement, FIGURE_NAMES.agreement_columns)
        speeds, speed_note = _read_csv(self.run_dir / FIGURE_NAMES.recovered_velocity,
                                       FIGURE_NAMES.recovered_velocity_columns)
        if not (score_note or speed_note) and scores is None and speeds is None:
            return ""
        title = "Agreement between methods"
        anchor = self._anchor(2, "agreement", title)
        parts = [score_note, speed_note,
                 "<p>Each method's volume against a reference method's volume, as for a recording without ground "
                 "truth: per dataset the score at the instant where the two agree least (that instant in "
                 "brackets), and the streamwise velocity each method's own volumes show along the beamlets it "
                 "found (valid slices only).</p>"]
        frames = [f for f in (scores, speeds) if f is not None]
        for dataset in dict.fromkeys(str(d) for f in frames for d in f["dataset"]):
            parts.append(f"<h3>{_e(dataset)}</h3>")
            if scores is not None and len(rows := scores[scores["dataset"].astype(str) == dataset]):
                parts += [self._agreement_table(rows, column) for column in FIGURE_NAMES.agreement_scores
                          if column.name in rows]
            if speeds is not None and len(rows := speeds[speeds["dataset"].astype(str) == dataset]):
                parts.append(self._recovered_velocity(dataset, rows))
        return _section("agreement", anchor, title, "".join(parts), 2)

    @staticmethod
    def _agreement_table(rows: pd.DataFrame, column: Column) -> str:
        """Method × reference: the worst value of ``column`` over the instants, and that instant."""
        methods = list(dict.fromkeys(str(m) for m in rows["method"]))
        named = set(str(r) for r in rows["reference"])
        # the truth first, then the methods in their order, then any other reference
        references = list(dict.fromkeys(r for r in (TRUTH_METHOD, *methods, *sorted(named)) if r in named))
        cells_of = []
        for method in methods:
            cells = [Cell(_coloured(method, _method_colour(method)), ("text",))]
            for reference in references:
                pair = rows[(rows["method"].astype(str) == method) & (rows["reference"].astype(str) == reference)]
                pair = pair[pd.to_numeric(pair[column.name], errors="coerce").notna()]
                if not len(pair):
                    cells.append(Cell("–"))
                    continue
                values = pd.to_numeric(pair[column.name])
                worst = pair.loc[values.idxmin() if column.better == "higher" else values.idxmax()]
                cells.append(Cell(f"{_e(column.text(float(worst[column.name])))} "
                                  f'<span class="tag">(t{_e(worst["instant"])})</span>'))
            cells_of.append(("", cells))
        better = {"higher": "higher is better", "lower": "lower is better"}.get(column.better, "")
        return (f"<h4>{_e(column.heading)} ({_e(better)}), worst instant</h4>"
                + _table(["method \\ reference", *references], cells_of))

    @staticmethod
    def _recovered_velocity(dataset: str, rows: pd.DataFrame) -> str:
        """u(z) per beamlet, one colour per method (a series per pair of instants when there are several)."""
        pairs = list(dict.fromkeys(rows["pair"]))
        series = []
        truth_first = rows.assign(method=rows["method"].astype(str)).sort_values(
            "method", key=lambda m: m != TRUTH_METHOD, kind="stable")
        for (method, pair), table in truth_first.groupby(["method", "pair"], sort=False):
            label = method if len(pairs) == 1 else f"{method} (pair {pair})"
            series.append(figures.Series(label, _method_colour(method), table))
        title = f"{dataset}: velocity recovered by each method"
        image = figures.velocity(series, None, None, lambda z: z, "z (µm)")
        return f"<h4>{_e(title)}</h4>" + _image(image, title)

    # ---------------------------------------------------------- per dataset
    def _convergence(self, dataset: str) -> str:
        title = f"{dataset}: convergence"
        anchor = self._anchor(3, "convergence", title, dataset)
        needed = {"iteration", "wall_s", "instant"}
        histories = {j.key: h for j in self.jobs_of(dataset)
                     if j.ok and (h := j.table("history")) is not None and needed <= set(h)}
        shown, note = self._figure_jobs(self.jobs_of(dataset), None, lambda j: j.key in histories)
        series = [figures.Series(j.label, j.colour, histories[j.key]) for j in shown]
        columns = [c for c in self.columns if c.headline and c.scope != "job"
                   and any(c.name in s.table and s.table[c.name].notna().any() for s in series)]
        with_error = any(figures.diagnostic_column(s.table) for s in series)
        if not columns and not with_error:
            return _section("convergence", anchor, title, _note(
                "No job stored a history (history.parquet) with a score or a loss or residual."))
        notes = note + ("" if columns else _note("No engine scores in the histories (no ground truth): only the "
                                                 "methods' own loss or residual is plotted."))
        caption = ("<p>Top: each method's own diagnostic on its own axis, the relative projection residual "
                   "‖b − Ax‖/‖b‖ (classical methods) and the training loss (neural fields). Below: the headline "
                   "metrics of the iterates each method handed to the engine, scored by the same metric plug-ins, "
                   "with the same normalisation, as the tables (per-pair metrics drawn once). Line style: instant "
                   "(solid t0, dashed t1).</p>")
        image = figures.convergence(series, columns)
        return _section("convergence", anchor, title, notes + caption + _image(image, title))

    def _velocity(self, dataset: str) -> str:
        """The per-pair columns (velocity errors) and the velocity profiles of the velocity metric's table."""
        title = f"{dataset}: velocity"
        anchor = self._anchor(3, "velocity", title, dataset)
        jobs = [j for j in self.jobs_of(dataset) if j.ok]
        columns = self.scoped("pair", jobs)
        tables = {j.key: t for j in jobs if (t := j.table(FIGURE_NAMES.velocity_table)) is not None and len(t)}
        if not tables and not columns:
            return _section("velocity", anchor, title, _note(
                "No velocity results: the run has a single instant, no beamlets or no known displacement."))
        parts = [self._column_table(jobs, columns) + (
            "<p>Metrics of the pair of instants; the ground-truth row is the same metric on the true volumes, the "
            "floor that correlation allows on this grid.</p>") if columns else _note("No per-pair metric values.")]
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
            parts.append(_note("No true displacement is known for this dataset: the flow's profile is omitted."))
        if truth_volume is None:
            parts.append(_note("No ground-truth volumes: the correlation floor (velocity of the true volumes) is "
                               "omitted."))
        if series:
            coordinate, label = self._velocity_axis(dataset, jobs)
            image = figures.velocity(series, truth_volume, analytic, coordinate, label)
            parts.append(_image(image, title))
        return _section("velocity", anchor, title, "".join(parts))

    def _velocity_axis(self, dataset: str, jobs: list[JobView]) -> tuple[Callable[[np.ndarray], np.ndarray], str]:
        """Wall distance for a wall-bounded (turbulent) dataset, else z/H with H the channel height."""
        params = _json(jobs[0].value("dataset_params")) if jobs else {}
        if "wall_z_um" in params:
            wall = float(params["wall_z_um"])
            return (lambda z: z - wall), f"wall distance z − ({wall:g} µm) (µm)"
        height = params.get("channel_height_um")
        if height is None:
            grid = next((j.grid for j in jobs if j.grid is not None), None)
            height = (grid.bounds_um[2][1] - grid.bounds_um[2][0]) if grid is not None else 1800.0
        return (lambda z: z / float(height)), f"z / H (H = {float(height):g} µm)"

    # ---------------------------------------------------------- sweep
    def _study(self) -> str:
        study = self.study
        title = f"Study: {study.get('title', study.get('name', ''))}"
        anchor = self._anchor(2, "study", title)
        metric = str(study.get("metric", ""))
        instant = int(study.get("instant", 0))
        parts = [f"<p>Metric <code>{_e(metric)}</code> at instant t{_e(instant)}; rows "
                 f"<code>{_e(study.get('rows', '—'))}</code>, columns <code>{_e(study.get('columns') or '—')}</code>."
                 "</p>"]
        column = (self.declared(metric) or Column(metric, metric)) if metric in self.table else None
        if column is None:
            parts.append(_note(f"The results have no column {metric!r}: the study table is omitted."))
        for dataset in self.datasets():
            jobs = [j for j in self.jobs_of(dataset) if j.labels]
            if not jobs:
                continue
            parts.append(f"<h3>{_e(dataset)}</h3>")
            if column is not None:
                parts.append(self._study_tables(jobs, study, column, instant))
            times = [(j.label, float(v), j.colour) for j in jobs
                     if j.ok and _finite(v := j.value(FIGURE_NAMES.wall_time))]
            if times:
                labels, seconds, colours = zip(*times)
                parts.append("<h4>Time per job</h4>" + _image(figures.time_bars(labels, seconds, colours),
                                                             "wall time per job"))
        return f'<section class="study" id="{anchor}"><h2>{_e(title)}</h2>{"".join(parts)}</section>'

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
                parts.append(f"<h4>{_e(method)}: {_e(column.label)} over {_e(rows_key)} × {_e(columns_key)}</h4>")
                parts.append(self._pivot_html(grid, rows_key, column))
                parts.append(_image(figures.study_heatmap(grid, rows=rows_key, columns=columns_key,
                                                          metric=column.heading), f"{column.label} heat map"))
            return "".join(parts)
        keys = list(dict.fromkeys([k for k in (rows_key,) if k] + [k for j in ok for k in j.labels]))
        colours = {j.method: figures.method_colour(j.method) for j in ok}
        for key in keys:
            points = [j for j in ok if key in j.labels]
            if not points:
                continue
            table = self._pivot(points, key, None, at_instant)
            parts.append(f"<h4>{_e(column.label)} against {_e(key)}</h4>")
            parts.append(self._pivot_html(table, key, column))
            counts = [_view_count(v) for v in table.index] if key == "views" else []
            positions = counts if counts and None not in counts else None
            image = figures.study_lines(table, colours, key=key, metric=column.heading, positions=positions,
                                        x_label="number of views" if positions is not None else None)
            parts.append(_image(image, f"{column.label} vs {key}"))
            parts.append(self._study_headlines(points, key, positions))
        if not parts:
            parts.append(_note("No successful study point: the study table is empty."))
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
        return f"<h4>Headline columns against {_e(key)}</h4>" + _image(image, f"headline columns vs {key}") + caption

    @staticmethod
    def _pivot(points: list[JobView], rows_key: str, columns_key: str | None, value: Callable[[JobView], float]
               ) -> pd.DataFrame:
        """``value`` of each job with the ``rows_key`` values as index and the ``columns_key`` values (or the
        methods) as columns, both in the swept values' natural order (the mean where jobs share a cell)."""
        records = [{"row": j.labels[rows_key], "column": j.labels[columns_key] if columns_key else j.method,
                    "value": float(value(j))} for j in points]
        frame = pd.DataFrame(records)
        order_rows = sorted(dict.fromkeys(frame["row"]), key=_value_order(rows_key))
        order_columns = sorted(dict.fromkeys(frame["column"]), key=_value_order(columns_key or "method"))
        table = frame.groupby(["row", "column"], sort=False)["value"].mean().unstack("column")
        return table.reindex(index=order_rows, columns=order_columns)

    @staticmethod
    def _pivot_html(table: pd.DataFrame, rows_key: str, column: Column) -> str:
        values = table.to_numpy(dtype=float)
        best = _best_index(list(values.ravel()), column)
        columns = list(table.columns)
        rows = []
        for i, index in enumerate(table.index):
            cells = [Cell(_e(index), ("text",))]
            for j in range(len(columns)):
                flat = i * len(columns) + j
                cells.append(Cell(_e(column.text(values[i, j])), ("best",) if flat in best else ()))
            rows.append(("", cells))
        return _table([rows_key, *(str(c) for c in columns)], rows)

    # ---------------------------------------------------------- failures and metadata
    def _failed(self) -> str:
        failed = [j for j in self.jobs if not j.ok]
        anchor = "failed"
        self.toc.append((2, anchor, "Failed jobs"))
        if not failed:
            return _section("failed", anchor, "Failed jobs", "<p>None: every job succeeded.</p>", 2)
        items = []
        for job in failed:
            error = next((str(e) for e in job.rows["error"] if isinstance(e, str) and e), "no error message stored")
            trace = job.trace
            details = f"<details><summary>traceback</summary><pre>{_e(trace)}</pre></details>" if trace else ""
            items.append(f"<li><strong>{_e(job.label)}</strong> on {_e(job.dataset)}: "
                         f'<code class="error">{_e(error)}</code>{details}</li>')
        return _section("failed", anchor, "Failed jobs", f"<ul>{''.join(items)}</ul>", 2)

    def _warnings(self) -> str:
        """Every metric warning of every job: a metric skipped, with its file and the reason."""
        anchor, title = "warnings", "Metric warnings"
        self.toc.append((2, anchor, title))
        items = [f"<li><strong>{_e(job.label)}</strong> on {_e(job.dataset)}: <code>{_e(w)}</code></li>"
                 for job in self.jobs for w in job.warnings]
        if not items:
            return _section("warnings", anchor, title, "<p>None: every metric scored every job.</p>", 2)
        return _section("warnings", anchor, title, f"<ul>{''.join(items)}</ul>", 2)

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
        summary = _table(["item", "value"], [("", [Cell(_e(k), ("text",)), Cell(_e(v), ("text",))]) for k, v in pairs])
        headers = ["job", "method", "dataset", "status", "parameters", *varying, "job key"]
        rows = []
        for job in self.jobs:
            cells = [Cell(_swatch(job), ("text",)), Cell(_e(job.method), ("text",)), Cell(_e(job.dataset), ("text",)),
                     Cell(_e(job.value("status")), ("text",)), Cell(f"<code>{_e(job.param_text('params'))}</code>",
                                                                   ("text",))]
            cells += [Cell(_e(job.value(c)), ("text",)) for c in varying]
            cells.append(Cell(f"<code>{_e(job.key)}</code>", ("text",)))
            rows.append(("" if job.ok else "failed", cells))
        inputs = json.dumps(self.manifest.get("inputs", {}), indent=2, sort_keys=True, default=str)
        body = (summary + _table(headers, rows)
                + f"<details><summary>run inputs (run.json)</summary><pre>{_e(inputs)}</pre></details>")
        return _section("metadata", anchor, "Run metadata", body, 2)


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
    path = write_report(find_run(run, results_root), out, progress=progress)
    print(f"report: {path} ({path.stat().st_size / 1024:.0f} KiB)")
    return 0
