"""One job loop for ``bench run`` and ``bench sweep``: reconstruct, score, store; locally or on Ray.

A job is one (method, dataset) pair of a :class:`bench.run.plan.Plan`. Its
method receives the :class:`bench.core.problem.Problem` only; the
:class:`bench.scoring.evaluation.Evaluator` holds the truth and scores every iterate
the method reports and the final volumes. :func:`execute_jobs` runs pending
jobs in this process (``workers = 1``), in a process pool, or as Ray tasks;
each worker re-resolves its job from plain data (:class:`JobSpec`) and
refuses to run when the code there resolves it to another key.

Every job is computed into the job cache of the results root
(:func:`bench.store.results.job_cache`) under its lock, then linked into the run
folder: a job any earlier run computed is only linked, and two runs at the
same time split the jobs (one process waits for, or first skips, a job
another holds, then links what it stored).
"""

from __future__ import annotations

import functools
import json
import multiprocessing
import os
import socket
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Mapping

import numpy as np
import pandas as pd

from bench.core import threads as threads_policy
from bench.core.errors import BenchError
from bench.run.warm_up import warm_up
from bench.core.progress import note, progress_bar
from bench.scoring.evaluation import Evaluator, Monitor, check_volumes
from bench.core.motion import check_displacement
from bench.core.params import params_dict
from bench.core.problem import Problem, Reconstruction
from bench.scoring.profiles import PROFILE_NORMALISATION, beamlet_profiles
from bench.scoring.recovered_velocity import recovered_velocity
from bench.core.resources import ResourceMeter, git_commit, machine
from bench.run.sealed import run_sealed
from bench.store.results import ResultStore, now_iso
from bench.scoring.oracle import COLUMNS as ORACLE, oracle
from bench.scoring.time_to_quality import COLUMNS as TIME_TO_QUALITY, time_to_quality
from bench.core.truth import Truth

if TYPE_CHECKING:
    from bench.run.plan import Job, Plan

LoadCase = Callable[..., tuple[Problem, Truth]]


@dataclass
class JobResult:
    """What one job produced: job-level columns, values per instant, tables, the declared columns."""

    columns: dict[str, Any]
    values: list[dict[str, float]]
    recon: Reconstruction | None
    trace: str
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    declared: list[dict[str, Any]] = field(default_factory=list)


@contextmanager
def _method_bar(label: str, enabled: bool) -> Iterator[Callable[[int, int], None]]:
    """A progress bar driven by a method's ``progress(done, total)`` callback."""
    bar = progress_bar(desc=label, leave=False, enabled=enabled, unit="it", dynamic_ncols=True)

    def update(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        yield update
    finally:
        bar.close()


def metric_instances(plan: "Plan") -> list[Any]:
    """One instance of every metric of the plan, with its resolved parameters."""
    return [choice.cls(choice.params) for choice in plan.metrics]


def _normalisation(metrics: list[Any]) -> str:
    """The normalisation of every metric, or ``name:method`` pairs when they differ."""
    used = {m.name: getattr(m.params, "normalisation", None) for m in metrics}
    used = {name: method for name, method in used.items() if method is not None}
    if len(set(used.values())) <= 1:
        return next(iter(used.values()), "")
    return ",".join(f"{name}:{method}" for name, method in sorted(used.items()))


def _profiles(volumes: np.ndarray, problem: Problem, truth: Truth, evaluator: Evaluator) -> pd.DataFrame:
    """The x-profiles through the central beamlet of every instant (report figures)."""
    from bench.scoring.evaluation import Scoring

    scoring = Scoring(problem, truth, volumes)
    tables = []
    for instant in range(problem.n_instants):
        v, t = scoring.normalised(instant, PROFILE_NORMALISATION)
        table = beamlet_profiles(v, t if truth.volumes is not None else None, truth, problem.eval_grid, instant)
        tables.append(table.assign(instant=instant, normalisation=PROFILE_NORMALISATION))
    return pd.concat(tables, ignore_index=True)


def run_job(job: "Job", problem: Problem, truth: Truth, metrics: list[Any], *, progress: bool = True) -> JobResult:
    """Reconstruct and score one job.

    A method that raises (an iterate of the wrong shape included), or returns
    volumes of the wrong shape or with NaN/inf, gives status ``failed``
    (``recon`` None, the error in ``columns["error"]``, the traceback in
    ``trace``); KeyboardInterrupt passes through. Wall and CPU time exclude
    the engine's scoring of iterates.
    """
    threads_policy.apply()
    monitor = Monitor.for_job(metrics, problem, truth)
    evaluator = monitor.evaluator
    recon: Reconstruction | None = None
    error = trace = ""
    values: list[dict[str, float]] = [{} for _ in range(problem.n_instants)]
    tables: dict[str, pd.DataFrame] = {}
    with ResourceMeter(job.device) as meter, _method_bar(f"{job.method.name} on {job.dataset.name}", progress) as bar:
        try:
            method = job.method.cls(job.method.params)
            recon = run_sealed(lambda report: method.reconstruct(problem, progress=bar, monitor=report), monitor)
            if not isinstance(recon, Reconstruction):
                raise ValueError(f"reconstruct() returned {type(recon).__name__}, not a bench.core.problem.Reconstruction")
            check_volumes(recon.volumes, problem)
            if recon.displacement_um is not None:
                check_displacement(recon.displacement_um, problem.n_instants, problem.eval_grid, job.method.name)
        except Exception as exc:
            error, trace = f"{type(exc).__name__}: {exc}", traceback.format_exc()
        wall_s, cpu_s = monitor.elapsed()
    ok = not error
    if ok:
        scores = monitor.final(recon.iterations, recon.volumes, recon.displacement_um)
        values = scores.per_instant
        tables = {**scores.tables, "history": monitor.history(recon.history),
                  "profiles": _profiles(recon.volumes, problem, truth, evaluator)}
        if truth.volumes is None:  # a recording: the velocity the reconstruction shows, for bench.scoring.agreement
            tables["recovered_velocity"] = recovered_velocity(recon.volumes, problem)
    device = str(recon.device) if ok else job.device
    columns = {
        "status": "ok" if ok else "failed",
        "error": error,
        "wall_s": wall_s,
        "cpu_s": cpu_s,
        "scoring_s": monitor.scoring_wall_s,
        "iterate_block": float(max(monitor.blocks)),
        "peak_mem_mb": meter.peak_mem_mb,
        "peak_gpu_mem_mb": meter.peak_gpu_mem_mb,
        "iterations": int(recon.iterations) if ok else 0,
        "threads": meter.threads,
        "threading_layer": meter.threading_layer,
        "load_before": meter.load_before,
        "load_after": meter.load_after,
        "device": device,
        "baseline": bool(getattr(job.method.cls, "baseline", False)),
        "metric_warnings": "\n".join(evaluator.warnings),
        **({c.name: float("nan") for c in TIME_TO_QUALITY} if not ok else time_to_quality(tables["history"])),
        **({c.name: float("nan") for c in ORACLE} if not ok
           else oracle(monitor.oracle_rows(tables["history"]), monitor.returned_iteration)),
        "git_commit": git_commit(),
        "machine": machine(device),
        "timestamp": now_iso(),
    }
    declared = [c.to_dict() for c in (*evaluator.columns, *TIME_TO_QUALITY, *ORACLE)]
    return JobResult(columns, values, recon if ok else None, trace, tables, declared)


def store_job(cache: ResultStore, plan: "Plan", job: "Job", problem: Problem, truth: Truth, dataset_path: Path,
              metrics: list[Any], progress: bool) -> JobResult:
    """Run one job and write it into the job cache: artifacts, then its rows (without run columns)."""
    result = run_job(job, problem, truth, metrics, progress=progress)
    for warning in result.columns["metric_warnings"].splitlines():
        note(f"warning: {job.method.name} on {job.dataset.name}: {warning}")
    cache.write_artifacts(
        job.key,
        volumes=result.recon.volumes if result.recon is not None else None,
        displacement_um=result.recon.displacement_um if result.recon is not None else None,
        info=result.recon.info if result.recon is not None else None,
        truth=truth.volumes,
        grid=problem.eval_grid,
        times_s=problem.times_s,
        tables=result.tables,
        columns=result.declared,
        error=result.trace,
    )
    shared = {
        "job_key": job.key,
        "method": job.method.name,
        "params": job.method.params_json,
        "dataset": job.dataset.name,
        "dataset_params": job.dataset.params_json,
        "dataset_key": job.dataset.key,
        "dataset_path": str(dataset_path),
        "views": ",".join(map(str, plan.views)) if plan.views is not None else "all",
        "binning": plan.binning,
        "calibration": plan.calibration,
        "calibration_hash": plan.calibration_hash,
        "code_version": job.code_version,
        "normalisation": _normalisation(metrics),
        "metric_params": json.dumps({m.name: params_dict(m.params) for m in metrics}, sort_keys=True),
    }
    rows = [
        {**shared, "instant": i, "t_s": float(problem.times_s[i]), **result.values[i], **result.columns}
        for i in range(problem.n_instants)
    ]
    cache.write_part(job.key, rows)
    return result


def repetition_columns(job: "Job") -> dict[str, Any]:
    """The run columns of a job's repetition: ``repeat`` (0, 1, ...) and ``seeds`` (the ``--set`` lines of the
    seeds it used, :mod:`bench.run.repetition`)."""
    return {"repeat": job.repeat, "seeds": job.seeds}


def run_columns(plan: "Plan", extra: Mapping[str, Any]) -> dict[str, Any]:
    """The columns a run adds to every row of a job it links: ``run_id``, ``profile`` and ``extra``."""
    return {"run_id": plan.run_id, "profile": plan.profile, **extra}


# --------------------------------------------------------------------- executors
@dataclass(frozen=True)
class Pending:
    """A job still to run: its plan (for the run-level columns), the job, extra row columns."""

    plan: "Plan"
    job: "Job"
    extra: Mapping[str, Any] = field(default_factory=dict)

    def assignments(self) -> tuple[str, ...]:
        """The ``--set`` lines that re-create this job's plan on a worker."""
        plan, job = self.plan, self.job
        lines = [f"{c.name}.{k}={v}" for c in (job.method, job.dataset, *plan.metrics) for k, v in c.overrides.items()]
        return tuple(sorted([*lines, f"problem.binning={plan.binning}"]))


@dataclass(frozen=True)
class JobSpec:
    """Everything one job needs on another process or machine; plain data."""

    method: str
    dataset: str
    assignments: tuple[str, ...]
    views: tuple[int, ...] | None
    profile: str
    device: str
    calibration: str
    cache_dir: str
    dataset_path: str
    job_key: str
    since: float  # time.time() when the run began: a part stored later comes from a run beside it


@functools.lru_cache(maxsize=2)
def _cached_case(path: str, views: tuple[int, ...] | None, binning: int) -> tuple[Problem, Truth]:
    from bench.store.loading import load_case

    return load_case(Path(path), views=views, binning=binning)


def _compute_once(cache: ResultStore, key: str, since: float, compute: Callable[[], object]) -> bool:
    """With the job's lock held: ``compute()`` it into the cache unless the cache has it whole (ok, or stored
    after ``since`` by a run beside this one). True when computed here."""
    status = cache.job_status(key)
    stored_meanwhile = status is not None and cache.part_path(key).stat().st_mtime >= since
    if status == "ok" or stored_meanwhile:
        return False
    compute()
    return True


def execute(spec: JobSpec) -> tuple[str, bool]:
    """Run one job from its spec into the job cache, in whatever process this is (waiting for its lock);
    (job key, computed here)."""
    from bench.core import registry as plugin_registry
    from bench.run.plan import make_plan

    plan = make_plan(plugin_registry.default_registry(), methods=spec.method, datasets=spec.dataset,
                     profile=spec.profile, assignments=list(spec.assignments), views=spec.views, device=spec.device,
                     calibration=Path(spec.calibration) if spec.calibration else None,
                     data_root=Path(spec.dataset_path).parent)
    job = plan.jobs()[0]
    if job.key != spec.job_key:
        raise BenchError(f"job {spec.job_key} resolves to {job.key} on this worker: the code or plug-ins differ")
    cache = ResultStore(Path(spec.cache_dir))

    def compute() -> None:
        problem, truth = _cached_case(spec.dataset_path, plan.views, plan.binning)
        store_job(cache, plan, job, problem, truth, Path(spec.dataset_path), metric_instances(plan), progress=False)

    with cache.lock(job.key):
        return job.key, _compute_once(cache, job.key, spec.since, compute)


def _worker_threads(threads: int) -> None:
    """Share the cores between pool workers: the thread policy of :mod:`bench.core.threads` with ``threads``."""
    os.environ[threads_policy.THREADS_VAR] = str(threads)


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast (Ray itself retries for minutes) when ``host:port`` does not accept connections."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout_s):
            pass
    except (OSError, ValueError) as exc:
        raise BenchError(f"cannot reach a Ray cluster at {address}: {exc}; check --address (host:port of "
                         "the head node) or drop it to start a local one") from None


def _run_pool(specs: list[JobSpec], workers: int, on_done: Callable[[str, bool], None]) -> None:
    """Run the jobs in fresh worker processes (spawned: forking after OpenMP, torch or numba threads ran here,
    e.g. to build a dataset, can kill the child)."""
    threads = max(1, threads_policy.policy_threads() // workers)
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_worker_threads, initargs=(threads,)) as pool:
        futures = [pool.submit(execute, spec) for spec in specs]
        for future in as_completed(futures):
            on_done(*future.result())


def _run_ray(specs: list[JobSpec], *, address: str | None, cpus_per_job: float, workers: int,
             on_done: Callable[[str, bool], None]) -> None:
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
            on_done(*ray.get(done[0]))
    finally:
        if started_here:
            ray.shutdown()


def check_workers(workers: int) -> int:
    """``workers`` if it is a whole number ≥ 1 of parallel jobs, else a :class:`BenchError`."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise BenchError(f"--workers must be a whole number ≥ 1 of parallel jobs, not {workers}")
    return workers


def execute_jobs(
    store: ResultStore,
    pending: list[Pending],
    *,
    cache: ResultStore,
    data_root: Path,
    executor: str = "local",
    workers: int = 1,
    address: str | None = None,
    cpus_per_job: float = 1.0,
    progress: bool = True,
    ensure_dataset: Callable[..., Path] | None = None,
    load_case: LoadCase | None = None,
    on_done: Callable[[str, bool], None] = lambda key, computed: None,
) -> None:
    """Link the pending jobs ``cache`` holds, build each dataset the others need once, then run those.

    Jobs are computed into ``cache`` and then linked into ``store`` (by
    this process only: a run folder appears with its first finished job).
    ``on_done(key, computed)`` follows every job (``computed`` False when it
    came from the cache). ``executor = "local"`` with one worker runs in this
    process and loads each case once, skipping a job another process holds
    until the others are done (``ensure_dataset`` and ``load_case`` default
    to :mod:`bench.store.datasets`); more workers use a process pool; ``"ray"``
    submits Ray tasks (a local instance, or the cluster at ``address``).
    """
    check_workers(workers)
    since = time.time()

    def link(item: Pending, computed: bool) -> None:
        """Copy a job from the cache into the run folder (with its lock held: another run may link it too)."""
        store.link_job(cache, item.job.key, run_columns(item.plan, item.extra))
        on_done(item.job.key, computed)

    def link_locked(key: str, computed: bool) -> None:
        with cache.lock(key):
            link(by_key[key], computed)

    by_key = {item.job.key: item for item in pending}
    todo = []
    for item in pending:
        if cache.job_status(item.job.key) == "ok":
            link_locked(item.job.key, False)
        else:
            todo.append(item)
    if not todo:
        return
    from bench.store import datasets, loading

    ensure_dataset = ensure_dataset or datasets.ensure_dataset
    load_case = load_case or loading.load_case
    paths: dict[str, Path] = {}
    for item in todo:
        dataset, calibration = item.job.dataset, item.plan.calibration
        if dataset.key not in paths:
            options = {"calibration": Path(calibration)} if calibration else {}
            paths[dataset.key] = Path(ensure_dataset(dataset.name, root=Path(data_root),
                                                     overrides=dict(dataset.overrides),
                                                     profile=item.plan.profile, progress=progress, **options))
    if executor == "local":
        warm_up()  # compiled here once, so that no job's time holds numba's compilation (module bench.run.warm_up)
    if executor == "local" and workers <= 1:
        cases: dict[tuple, tuple[Problem, Truth]] = {}

        def compute(item: Pending) -> None:
            plan, job = item.plan, item.job
            path = paths[job.dataset.key]
            key = (str(path), plan.views, plan.binning)
            if key not in cases:
                cases.clear()
                cases[key] = load_case(path, views=plan.views, binning=plan.binning)
            store_job(cache, plan, job, *cases[key], path, metric_instances(plan), progress)

        def finish(item: Pending, wait: bool) -> bool:
            """Compute (or find) ``item`` under its lock and link it; False when ``wait`` is False and another
            process holds the lock."""
            with cache.lock(item.job.key, wait=wait) as held:
                if held:
                    link(item, _compute_once(cache, item.job.key, since, lambda: compute(item)))
            return held

        held_elsewhere = [item for item in todo if not finish(item, wait=False)]
        for item in held_elsewhere:
            finish(item, wait=True)
        return
    specs = [JobSpec(item.job.method.name, item.job.dataset.name, item.assignments(), item.plan.views,
                     item.plan.profile, item.job.device, item.plan.calibration, str(cache.run_dir),
                     str(paths[item.job.dataset.key]), item.job.key, since)
             for item in todo]
    if executor == "ray":
        _run_ray(specs, address=address, cpus_per_job=cpus_per_job, workers=workers, on_done=link_locked)
    else:
        _run_pool(specs, workers, link_locked)
