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
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from bench.core import registry as plugin_registry
from bench.core.progress import progress_bar
from bench.run.plan import Job, Plan, digest, make_plan
from bench.core.columns import ENGINE_COLUMNS
from bench.core.errors import BenchError
from bench.core.files import writable_dir
from bench.core.geometry import FIMicGeometry, parse_views
from bench.run.jobs import Pending, check_workers, execute_jobs, metric_instances, repetition_columns
from bench.run.runner import write_summary
from bench.report.jobs import job_label
from bench.store.results import ResultStore, job_cache
from bench.run.study import BUDGET, Study, dataset_instants, load_study


def _assignments(overrides: dict[str, Any]) -> tuple[str, ...]:
    return tuple(f"{key}={value}" for key, value in sorted(overrides.items()))


@dataclass(frozen=True)
class PlannedPoint:
    """A study point resolved into a runner plan and one of its jobs (one per repetition)."""

    plan: Plan
    job: Job
    assignments: tuple[str, ...]
    labels: dict[str, Any]


def plan_sweep(study: Study, *, profile: str, device: str, registry: plugin_registry.Registry,
               calibration: Path | None = None, imaging: str | None = None,
               data_root: Path | None = None) -> list[PlannedPoint]:
    """Every point resolved and the study checked (module :mod:`bench.run.study`); raises before anything runs.
    A dataset may be a recording imported under ``data_root``."""
    study.check_plugins({kind: registry.names(kind) for kind in plugin_registry.KINDS})
    geometry = FIMicGeometry.from_csv(calibration) if calibration is not None else None
    planned = []
    budgeted = [m for m in study.methods
                if BUDGET in {f.name for f in dataclasses.fields(registry.get("methods", m).Params)}]
    for point in study.points(geometry, registry.names("metrics"), budgeted):
        assignments = _assignments(point.overrides)
        try:
            plan = make_plan(registry, methods=point.method, datasets=point.dataset, profile=profile,
                             assignments=list(assignments), views=point.views, device=device,
                             calibration=calibration, imaging=imaging, data_root=data_root, repeat=point.repeat)
        except BenchError as exc:
            raise study.error(f"point {point.method} on {point.dataset} {point.labels}: {exc}") from None
        instants = dataset_instants(plan.datasets[0].params)
        if instants is not None:
            study.check_instant(point.dataset, instants)
        planned += [PlannedPoint(plan, job, assignments, point.labels) for job in plan.jobs()]
    if not planned:
        raise study.error("expands to no points")
    declared = {c.name for m in metric_instances(planned[0].plan) for c in m.columns()}
    study.check_metric(declared | {c.name for c in ENGINE_COLUMNS})
    return planned


def sweep_id(study: Study, profile: str, planned: list[PlannedPoint]) -> str:
    """``study-<name>-<profile>-<hash of every job key>``."""
    return f"study-{study.name}-{profile}-{digest(sorted(p.job.key for p in planned))}"


def study_table(study: Study, table: pd.DataFrame) -> pd.DataFrame:
    """The study's metric at its instant: rows × columns of the swept labels (one row per point, named by the
    key it moves, in ``one_at_a_time`` mode), one column per method (the median over a point's repetitions)."""
    if not len(table) or study.metric not in table:
        return pd.DataFrame()
    ok = table[(table["status"] == "ok") & (table["instant"] == study.instant)].copy()
    labels = ok["study_labels"].map(json.loads)
    if study.mode == "one_at_a_time":  # one key moves per point: name the point by it, in file order
        combos = study.combinations()
        order = {_point_label(combo): i for i, combo in enumerate(combos)}
        ok["point"] = labels.map(_point_label)
        if "baseline" in ok:  # a baseline has no budget: its one job stands at every budget's point
            budgets = [_point_label(c) for c in combos if list(c) == [BUDGET]]
            at_budget = ok["baseline"].astype(bool) & ok["point"].isin(budgets)
            spread = [ok[at_budget].assign(point=label) for label in budgets]
            ok = pd.concat([ok[~at_budget], *spread], ignore_index=True)
        table = ok.pivot_table(index="point", columns="method", values=[study.metric, "wall_s"], aggfunc="median",
                               sort=False)
        return table.sort_index(key=lambda values: values.map(lambda v: order.get(v, len(order))))
    for key in {k for item in labels for k in item}:
        ok[key] = labels.map(lambda item, k=key: item.get(k, "(fixed)"))
    index = [k for k in (study.rows, study.columns) if k and k in ok]
    if study.rows == "views" and "views" in ok:
        ok["n_views"] = ok["views"].map(lambda text: len(parse_views(text) or FIMicGeometry.default().view_numbers))
        index = ["n_views", *index]
    if not index:
        return ok[["method", study.metric]]
    table = ok.pivot_table(index=index, columns="method", values=[study.metric, "wall_s"], aggfunc="median", sort=False)
    return table.sort_index(key=lambda values: values.map(_swept_order))


def _point_label(labels: dict[str, Any]) -> str:
    """``time_budget_s = 30.0``: the swept key and value of a one-at-a-time point."""
    return ", ".join(f"{key} = {value}" for key, value in labels.items())


def _swept_order(value: Any) -> tuple[int, float, str]:
    """Numbers in numeric order, then text in text order (swept values of one key are one or the other)."""
    return (0, float(value), "") if isinstance(value, (int, float)) and not isinstance(value, bool) else \
        (1, 0.0, str(value))


def cli_sweep(args: argparse.Namespace) -> tuple[int, Path]:
    """``python -m bench sweep STUDY``: (0 when every point succeeded, 1 when any failed; the run folder)."""
    check_workers(args.workers)
    study = load_study(args.study).for_profile(args.profile)
    registry = plugin_registry.default_registry()
    planned = plan_sweep(study, profile=args.profile, device=args.device, registry=registry,
                         calibration=args.calibration, imaging=args.imaging, data_root=Path(args.data))
    out = writable_dir(Path(args.out), "results folder", "choose another with --out DIR")
    run_dir = out / sweep_id(study, args.profile, planned)
    info = {"name": study.name, "title": study.title, "rows": study.rows, "columns": study.columns,
            "metric": study.metric, "instant": study.instant, "file": str(args.study)}
    store = ResultStore.open(run_dir, inputs={"study": info, "profile": args.profile, "device": args.device},
                             view_numbers=planned[0].plan.view_numbers if planned else None)
    pending = [
        Pending(point.plan, point.job, {"run_id": run_dir.name, "study": study.name, "study_title": study.title,
                                        "study_labels": json.dumps(point.labels, sort_keys=True),
                                        **repetition_columns(point.job)})
        for point in planned if store.job_status(point.job.key) != "ok"
    ]
    skipped = len(planned) - len(pending)
    computed: list[str] = []

    def done(key: str, here: bool) -> None:
        if here:
            computed.append(key)
        bar.update()

    with progress_bar(total=len(planned), initial=skipped, desc=study.name, unit="job", enabled=not args.quiet,
                      per_line=True) as bar:
        execute_jobs(store, pending, cache=job_cache(out), data_root=Path(args.data), executor=args.executor,
                     workers=args.workers, address=args.address, cpus_per_job=args.cpus_per_job,
                     progress=not args.quiet, on_done=done)
    results_path = store.rebuild()
    table = store.read()
    if len(table):  # one summary row per study point: its method and swept values
        points = [job_label(m, json.loads(labels)) for m, labels in zip(table["method"], table["study_labels"])]
        write_summary(store, table.assign(method=points))
    print(f"sweep {run_dir.name}: {len(computed)} job(s) computed, {len(pending) - len(computed)} reused from "
          f"earlier runs, {skipped} already stored")
    print(f"{study.title}: {study.metric} at instant {study.instant}")
    print(study_table(study, table).to_string(float_format=lambda v: f"{v:.4g}"))
    failed = table[table["status"] != "ok"].drop_duplicates("job_key") if len(table) else table
    for row in failed.itertuples():
        print(f"failed: {row.method} on {row.dataset} {row.study_labels}: {row.error}")
    print(f"results: {results_path}")
    return (1 if len(failed) else 0), run_dir
