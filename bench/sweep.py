"""``python -m bench sweep STUDY``: every point of a study as an independent job.

A job is a pure function of its :class:`JobSpec` (method, overrides,
dataset, views, profile, device): it loads the already built dataset, runs
the method, and writes its own part file into the sweep's results folder.
Points already stored are skipped, so an interrupted sweep, or one whose
worker was lost, resumes by running the same command again.

Executors: ``local`` (a process pool, the default) and ``ray`` (Ray tasks on
an existing cluster given by ``--address``, otherwise a local one). Each Ray
task declares the CPUs (and, for CUDA jobs, the GPU) it needs.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
from tqdm.auto import tqdm

from bench import registry as plugin_registry
from bench import runner
from bench.geometry import FIMicGeometry, parse_views
from bench.jobs import Pending, execute_jobs
from bench.results import ResultStore
from bench.study import Study, StudyError, load_study


def _assignments(overrides: dict[str, Any]) -> tuple[str, ...]:
    return tuple(f"{key}={value}" for key, value in sorted(overrides.items()))


@dataclass(frozen=True)
class PlannedPoint:
    """A study point resolved into a runner plan and its single job."""

    plan: runner.Plan
    job: runner.Job
    assignments: tuple[str, ...]
    labels: dict[str, Any]


def plan_sweep(study: Study, *, profile: str, device: str, registry: plugin_registry.Registry
               ) -> list[PlannedPoint]:
    """Every point resolved; bad keys or values raise before anything runs."""
    planned = []
    for point in study.points():
        assignments = _assignments(point.overrides)
        plan = runner.make_plan(registry, methods=point.method, datasets=point.dataset, profile=profile,
                                assignments=list(assignments), views=point.views, device=device)
        planned.append(PlannedPoint(plan, plan.jobs()[0], assignments, point.labels))
    if not planned:
        raise StudyError(f"study {study.name} expands to no points")
    return planned


def sweep_id(study: Study, profile: str, planned: list[PlannedPoint]) -> str:
    """``study-<name>-<profile>-<hash of every job key>``."""
    return f"study-{study.name}-{profile}-{runner.digest(sorted(p.job.key for p in planned))}"


def study_table(study: Study, table: pd.DataFrame) -> pd.DataFrame:
    """The study's metric at its instant: rows × columns of the swept labels, one column per method."""
    if not len(table) or study.metric not in table:
        return pd.DataFrame()
    ok = table[(table["status"] == "ok") & (table["instant"] == study.instant)].copy()
    labels = ok["study_labels"].map(json.loads)
    for key in {k for item in labels for k in item}:
        ok[key] = labels.map(lambda item, k=key: item.get(k, "(fixed)"))
    index = [k for k in (study.rows, study.columns) if k and k in ok]
    if study.rows == "views" and "views" in ok:
        ok["n_views"] = ok["views"].map(lambda text: len(parse_views(text) or FIMicGeometry.default().view_numbers))
        index = ["n_views", *index]
    if not index:
        return ok[["method", study.metric]]
    table = ok.pivot_table(index=index, columns="method", values=[study.metric, "wall_s"], aggfunc="mean", sort=False)
    return table.sort_index(level=0) if index[0] == "n_views" else table


def cli_sweep(args: argparse.Namespace) -> tuple[int, Path]:
    """``python -m bench sweep STUDY``: (0 when every point succeeded, 1 when any failed; the run folder)."""
    study = load_study(args.study)
    registry = plugin_registry.default_registry()
    planned = plan_sweep(study, profile=args.profile, device=args.device, registry=registry)
    run_dir = Path(args.out) / sweep_id(study, args.profile, planned)
    info = {"name": study.name, "title": study.title, "rows": study.rows, "columns": study.columns,
            "metric": study.metric, "instant": study.instant, "file": str(args.study)}
    store = ResultStore.open(run_dir, inputs={"study": info, "profile": args.profile, "device": args.device})
    pending = [
        Pending(point.plan, point.job, {"run_id": run_dir.name, "study": study.name, "study_title": study.title,
                                        "study_labels": json.dumps(point.labels, sort_keys=True)})
        for point in planned if store.job_status(point.job.key) != "ok"
    ]
    skipped = len(planned) - len(pending)
    with tqdm(total=len(planned), initial=skipped, desc=study.name, unit="job", disable=args.quiet) as bar:
        execute_jobs(store, pending, data_root=Path(args.data), executor=args.executor, workers=args.workers,
                     address=args.address, cpus_per_job=args.cpus_per_job, progress=not args.quiet,
                     on_done=lambda _: bar.update())
    store.rebuild()
    table = store.read()
    print(f"sweep {run_dir.name}: {len(pending)} job(s) computed, {skipped} already stored")
    print(f"{study.title}: {study.metric} at instant {study.instant}")
    print(study_table(study, table).to_string(float_format=lambda v: f"{v:.4g}"))
    failed = table[table["status"] != "ok"].drop_duplicates("job_key") if len(table) else table
    for row in failed.itertuples():
        print(f"failed: {row.method} on {row.dataset} {row.study_labels}: {row.error}")
    print(f"results: {run_dir / 'results.parquet'}")
    return (1 if len(failed) else 0), run_dir
