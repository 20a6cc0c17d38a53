"""The report's view of a run's jobs: rows, labels, colours and artifacts, in the order the report shows them."""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from typing import Any, Callable

import pandas as pd

from bench.core.errors import BenchError
from bench.core.geometry import parse_views
from bench.report import figures
from bench.store.reader import StoredJob, StoredRun

LOAD_COLUMNS = ("load_before", "load_after")  # 1-minute load average at a job's start and end (bench.core.resources)
CORES = re.compile(r"\b(\d+) CPUs\b")  # the core count in a row's machine description (bench.core.resources.machine)

def finite(value: Any) -> bool:
    try:
        return math.isfinite(float(value))
    except (TypeError, ValueError):
        return False


@dataclass
class JobView:
    """One stored job: its rows (one per instant), label, colour and artifacts (:class:`StoredJob`)."""

    key: str
    method: str
    dataset: str
    rows: pd.DataFrame
    stored: StoredJob
    labels: dict[str, Any]
    label: str = ""
    colour: str = "C0"
    group: str = ""
    """The label without the repetition: the leaderboard's row, shared by a job's repetitions."""

    @property
    def repeat(self) -> int:
        """The job's repetition in its run (0 for runs without repetitions)."""
        value = self.value("repeat")
        return int(value) if finite(value) else 0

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
        return max((float(v) for c in LOAD_COLUMNS if finite(v := self.value(c))), default=math.nan)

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
        return next((v for v in values if finite(v)), values[0] if values else math.nan)

    def param_text(self, column: str) -> str:
        """``key=value, …`` of a JSON parameter column (``params`` or ``dataset_params``)."""
        return ", ".join(f"{k}={v}" for k, v in json_dict(self.value(column)).items())


def json_dict(text: Any) -> dict[str, Any]:
    if not isinstance(text, str) or not text:
        return {}
    try:
        value = json.loads(text)
    except ValueError:
        return {}
    return value if isinstance(value, dict) else {}


def job_label(method: str, labels: dict[str, Any]) -> str:
    """``hash[levels=12,features=2]`` from the swept values (a study key's own plug-in prefix dropped)."""
    if not labels:
        return method
    parts = [f"{k.removeprefix(method + '.')}={v}" for k, v in labels.items()]
    return f"{method}[{','.join(parts)}]"


def view_count(views: Any, all_views: int | None) -> int | None:
    """The number of views of a view subset (``"9,10,11"``: 3; ``"all"``: ``all_views``, the run's
    calibration's), None when the text is no view list."""
    try:
        parsed = parse_views(str(views))
    except BenchError:
        return None
    return all_views if parsed is None else len(parsed)


def value_order(key: str, all_views: int | None) -> Callable[[Any], tuple]:
    """Sort key of a swept value: numbers by value, view subsets by their number of views (``all``:
    ``all_views``), text by text."""

    def order(value: Any) -> tuple:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return (0, float(value), "")
        if key == "views" and isinstance(value, str) and (count := view_count(value, all_views)) is not None:
            return (1, float(count), value)
        return (2, 0.0, str(value))

    return order


def load_jobs(run: StoredRun, table: pd.DataFrame) -> list[JobView]:
    """The run's jobs, ordered by method, swept values and repetition, each with a unique label (``r1``, ``r2``
    after a repetition's) and its method's colour (a shade of it per study point when a method has several)."""
    jobs = []
    for key, rows in table.groupby("job_key", sort=False):
        first = rows.iloc[0]
        labels = json_dict(first.get("study_labels"))
        jobs.append(JobView(str(key), str(first["method"]), str(first["dataset"]),
                            rows.sort_values("instant").reset_index(drop=True),
                            run.job(str(key)), labels))

    def order(job: JobView) -> tuple:
        all_views = len(run.view_numbers) if run.view_numbers is not None else None
        return (job.dataset, job.method, *(value_order(k, all_views)(v) for k, v in job.labels.items()), job.repeat,
                job.key)

    jobs.sort(key=order)
    seen: dict[tuple[str, str], int] = {}
    for job in jobs:
        job.group = job_label(job.method, job.labels)
        job.label = job.group + (f" r{job.repeat}" if job.repeat else "")
        count = seen.get((job.dataset, job.label), 0)
        seen[(job.dataset, job.label)] = count + 1
        if count:
            job.label += f" #{count + 1}"
    variants: dict[str, list[str]] = {}
    for job in jobs:
        variants.setdefault(job.method, [])
        if job.group not in variants[job.method]:
            variants[job.method].append(job.group)
    for job in jobs:  # the repetitions of a point share its colour
        labels = variants[job.method]
        job.colour = figures.variant_colour(figures.method_colour(job.method), labels.index(job.group), len(labels))
    return jobs
