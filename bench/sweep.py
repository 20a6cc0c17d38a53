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
import os
import socket
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import pandas as pd
from tqdm.auto import tqdm

from bench import registry as plugin_registry
from bench import runner
from bench.errors import BenchError
from bench.geometry import FIMicGeometry, parse_views
from bench.results import ResultStore
from bench.study import Study, StudyError, load_study


@dataclass(frozen=True)
class JobSpec:
    """Everything one sweep job needs; plain data, so it travels to any worker."""

    method: str
    dataset: str
    assignments: tuple[str, ...]
    views: tuple[int, ...] | None
    profile: str
    device: str
    run_dir: str
    dataset_path: str
    job_key: str
    extra: dict[str, Any]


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


def execute(spec: JobSpec) -> str:
    """Run one sweep job in whatever process this is; return its job key."""
    registry = plugin_registry.default_registry()
    plan = runner.make_plan(registry, methods=spec.method, datasets=spec.dataset, profile=spec.profile,
                            assignments=list(spec.assignments), views=spec.views, device=spec.device)
    job = plan.jobs()[0]
    if job.key != spec.job_key:
        raise BenchError(f"job {spec.job_key} resolves to {job.key} on this worker: the code or plug-ins differ")
    from bench.dataset_store import load_problem

    problem = load_problem(Path(spec.dataset_path), views=plan.views, binning=plan.binning)
    store = ResultStore(Path(spec.run_dir))
    runner.store_job(store, plan, job, problem, Path(spec.dataset_path), runner.metric_instances(plan),
                     progress=False, extra=spec.extra)
    return job.key


def _limit_threads(threads: int) -> None:
    """Share the cores between pool workers (torch and numba)."""
    import numba
    import torch

    torch.set_num_threads(threads)
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))


def run_local(specs: list[JobSpec], workers: int, on_done: Callable[[str], None]) -> None:
    """Run the jobs in a pool of ``workers`` processes (in this process when ``workers`` is 1)."""
    if workers <= 1:
        for spec in specs:
            on_done(execute(spec))
        return
    threads = max(1, (os.cpu_count() or 1) // workers)
    with ProcessPoolExecutor(max_workers=workers, initializer=_limit_threads, initargs=(threads,)) as pool:
        futures = [pool.submit(execute, spec) for spec in specs]
        for future in as_completed(futures):
            on_done(future.result())


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast (Ray itself retries for minutes) when ``host:port`` does not accept connections."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout_s):
            pass
    except (OSError, ValueError) as exc:
        raise BenchError(f"cannot reach a Ray cluster at {address}: {exc}; check --address (host:port of "
                         "the head node) or drop it to start a local one") from None


def run_ray(specs: list[JobSpec], *, address: str | None, cpus_per_job: float, workers: int,
            on_done: Callable[[str], None]) -> None:
    """Run the jobs as Ray tasks; a CUDA job also asks for one GPU."""
    try:
        import ray
    except ImportError:
        raise BenchError("the ray executor needs Ray: pip install '.[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        if address and address != "auto":
            _check_reachable(address)
        try:
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=max(workers, 1) * cpus_per_job, include_dashboard=False, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise BenchError(f"cannot reach a Ray cluster at {address or 'a new local instance'}: {exc}; "
                             "check --address (host:port of the head node) or drop it to start a local one") from None
    try:
        task = ray.remote(execute)
        pending = [task.options(num_cpus=cpus_per_job, num_gpus=1 if spec.device.startswith("cuda") else 0)
                   .remote(spec) for spec in specs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            on_done(ray.get(done[0]))
    finally:
        if started_here:
            ray.shutdown()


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


def cli_sweep(args: argparse.Namespace) -> int:
    """``python -m bench sweep STUDY``: 0 when every point succeeded, 1 when any failed."""
    study = load_study(args.study)
    registry = plugin_registry.default_registry()
    planned = plan_sweep(study, profile=args.profile, device=args.device, registry=registry)
    run_dir = Path(args.out) / sweep_id(study, args.profile, planned)
    info = {"name": study.name, "title": study.title, "rows": study.rows, "columns": study.columns,
            "metric": study.metric, "instant": study.instant, "file": str(args.study)}
    store = ResultStore.open(run_dir, inputs={"study": info, "profile": args.profile, "device": args.device})
    from bench.dataset_store import ensure_dataset

    paths: dict[str, Path] = {}
    specs = []
    for point in planned:
        job = point.job
        if store.job_status(job.key) == "ok":
            continue
        dataset = job.dataset
        if dataset.key not in paths:  # build each dataset once, before the workers start
            paths[dataset.key] = ensure_dataset(dataset.name, root=Path(args.data), overrides=dict(dataset.overrides),
                                                profile=args.profile, progress=not args.quiet)
        extra = {"run_id": run_dir.name, "study": study.name, "study_title": study.title,
                 "study_labels": json.dumps(point.labels, sort_keys=True)}
        specs.append(JobSpec(job.method.name, dataset.name, point.assignments, point.plan.views,
                             args.profile, args.device, str(run_dir), str(paths[dataset.key]), job.key, extra))
    skipped = len(planned) - len(specs)
    with tqdm(total=len(planned), initial=skipped, desc=study.name, unit="job", disable=args.quiet) as bar:
        def done(_: str) -> None:
            bar.update()

        if args.executor == "ray":
            run_ray(specs, address=args.address, cpus_per_job=args.cpus_per_job, workers=args.workers, on_done=done)
        else:
            run_local(specs, args.workers, done)
    store.rebuild()
    table = store.read()
    print(f"sweep {run_dir.name}: {len(specs)} job(s) computed, {skipped} already stored")
    print(f"{study.title}: {study.metric} at instant {study.instant}")
    print(study_table(study, table).to_string(float_format=lambda v: f"{v:.4g}"))
    failed = table[table["status"] != "ok"].drop_duplicates("job_key") if len(table) else table
    for row in failed.itertuples():
        print(f"failed: {row.method} on {row.dataset} {row.study_labels}: {row.error}")
    print(f"results: {run_dir / 'results.parquet'}")
    if args.report:
        from bench import report

        report.cli_report(str(run_dir), results_root=Path(args.out), out=None, progress=not args.quiet)
    return 1 if len(failed) else 0

