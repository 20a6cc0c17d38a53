"""The run loop: every (method, dataset) job → metrics per instant → the results store.

``python -m bench run`` resolves a :class:`Plan` (plug-ins and their
parameters for a profile, ``--set plugin.key=value`` overrides, the view
subset and the image binning), names the run after a hash of those inputs
and runs each job not yet stored. A job is keyed by a hash of its method,
resolved parameters, dataset, views, binning and device: repeating a command
computes nothing, an interrupted run resumes with the first unfinished job,
and a job stored as failed is tried again.

The pseudo plug-in ``problem`` holds what the runner itself sets up:
``problem.binning`` is the pixel binning of the elemental images (quick
profile 4, paper 1), e.g. ``--set problem.binning=2``.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import re
import traceback
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from bench import registry as plugin_registry
from bench.errors import BenchError, ParameterError
from bench.geometry import parse_views
from bench.normalise import NormalisedMetric, normalise_pair
from bench.params import make_params, params_dict, parse_assignments
from bench.problem import Problem, Reconstruction
from bench.profiles import PROFILE_NORMALISATION, beamlet_profiles
from bench.resources import ResourceMeter, git_commit, machine
from bench.results import ResultStore, now_iso

PROBLEM = "problem"
SUMMARY_COLUMNS = ("method", "dataset", "instant", "status", "ssim", "psnr_db", "nrmse", "fwhm_um_z0",
                   "fwhm_truth_um_z0", "velocity_rms_pct", "truth_velocity_rms_pct", "iterations", "wall_s",
                   "peak_mem_mb")


@dataclass(frozen=True)
class ProblemParams:
    binning: int = 1
    """Pixel binning of the elemental images: 1, 2, 4 or 8 (quick profile: 4)."""

    def __post_init__(self) -> None:
        if self.binning not in (1, 2, 4, 8):
            raise ParameterError(f"problem.binning must be 1, 2, 4 or 8, not {self.binning}")


PROBLEM_PROFILES: dict[str, dict[str, Any]] = {"quick": {"binning": 4}, "paper": {"binning": 1}}


def digest(value: Any) -> str:
    """Short stable hash (12 hex digits) of a JSON-ready value."""
    text = json.dumps(value, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", text)


@dataclass(frozen=True)
class Choice:
    """A selected plug-in: its class, resolved ``params`` and the user's ``--set`` overrides."""

    cls: type
    params: Any
    overrides: Mapping[str, str] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.cls.name

    @property
    def params_dict(self) -> dict[str, Any]:
        return params_dict(self.params)

    @property
    def params_json(self) -> str:
        return json.dumps(self.params_dict, sort_keys=True)

    @property
    def key(self) -> str:
        """``<name>-<hash of params>``: names a dataset's build."""
        return f"{_safe(self.name)}-{digest(self.params_dict)}"


@dataclass(frozen=True)
class Job:
    """One (method, dataset) pair of a plan."""

    method: Choice
    dataset: Choice
    views: tuple[int, ...] | None
    binning: int

    @property
    def device(self) -> str:
        """The method's ``device`` parameter, or ``cpu`` for methods without one."""
        return str(getattr(self.method.params, "device", "cpu"))

    @property
    def key(self) -> str:
        """``<method>-<dataset>-<hash>`` of method, resolved params, dataset key, views, binning, device."""
        inputs = {
            "method": self.method.name,
            "params": self.method.params_dict,
            "dataset": self.dataset.key,
            "views": list(self.views) if self.views is not None else None,
            "binning": self.binning,
            "device": self.device,
        }
        return f"{_safe(self.method.name)}-{_safe(self.dataset.name)}-{digest(inputs)}"


@dataclass(frozen=True)
class Plan:
    """Everything that determines a run's results."""

    methods: tuple[Choice, ...]
    datasets: tuple[Choice, ...]
    metrics: tuple[Choice, ...]
    profile: str
    views: tuple[int, ...] | None
    binning: int

    def inputs(self) -> dict[str, Any]:
        """JSON-ready inputs of the run (sorted by name so order on the command line does not matter)."""

        def listing(choices: tuple[Choice, ...]) -> list[dict[str, Any]]:
            return [{"name": c.name, "params": c.params_dict} for c in sorted(choices, key=lambda c: c.name)]

        return {
            "methods": listing(self.methods),
            "datasets": listing(self.datasets),
            "metrics": listing(self.metrics),
            "profile": self.profile,
            "views": list(self.views) if self.views is not None else None,
            "binning": self.binning,
        }

    @property
    def run_id(self) -> str:
        return f"{self.profile}-{digest(self.inputs())}"

    def jobs(self) -> list[Job]:
        """Dataset-major, so each dataset's problem is loaded once."""
        return [Job(m, d, self.views, self.binning) for d in self.datasets for m in self.methods]


# --------------------------------------------------------------------- planning
def _names(text: str | None, kind: str, registry: plugin_registry.Registry) -> list[str]:
    if text is None:
        names = registry.names(kind)
    else:
        names = list(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    if not names:
        raise BenchError(f"no {kind} selected; available: {', '.join(registry.names(kind)) or 'none'}")
    for name in names:
        registry.get(kind, name)
    return names


def _resolve(cls: type, profile: str, overrides: Mapping[str, Any]) -> Any:
    """``cls.make_params`` with a parameter class's own ValueError/TypeError made a ParameterError."""
    try:
        return cls.make_params(profile, overrides)
    except (ValueError, TypeError) as exc:
        raise ParameterError(f"{cls.name}: {exc}") from None


def _route(assignments: list[str] | None, selected: Mapping[str, list[str]],
           registry: plugin_registry.Registry) -> dict[str, dict[str, str]]:
    """``["sart.iterations=20"]`` → ``{"sart": {"iterations": "20"}}``, checking the plug-in names."""
    routed: dict[str, dict[str, str]] = {}
    for target, value in parse_assignments(assignments).items():
        plugin, dot, key = target.partition(".")
        if not dot or not key:
            raise ParameterError(f"--set takes plugin.key=value (e.g. sart.iterations=20), not {target!r}")
        kinds = [kind for kind in plugin_registry.KINDS if plugin in registry.plugins[kind]]
        if plugin != PROBLEM and not kinds:
            known = sorted({PROBLEM, *(n for k in plugin_registry.KINDS for n in registry.names(k))})
            raise ParameterError(f"--set {target}: no plug-in named {plugin!r}; known: {', '.join(known)}")
        if len(kinds) > 1 or (plugin == PROBLEM and kinds):
            raise ParameterError(f"--set {target}: {plugin!r} names several plug-ins ({', '.join(kinds)}); rename one")
        if kinds and kinds[0] in selected and plugin not in selected[kinds[0]]:
            raise ParameterError(
                f"--set {target}: {kinds[0][:-1]} {plugin!r} is not in this run "
                f"(selected: {', '.join(selected[kinds[0]])})"
            )
        routed.setdefault(plugin, {})[key] = value
    return routed


def make_plan(
    registry: plugin_registry.Registry,
    *,
    methods: str | None = None,
    datasets: str | None = None,
    profile: str = "quick",
    assignments: list[str] | None = None,
    views: tuple[int, ...] | None = None,
    device: str = "cpu",
) -> Plan:
    """Resolve names and parameters; every metric of ``registry`` is computed.

    ``methods``/``datasets`` are comma-separated names (None: all). Methods
    whose ``Params`` have a ``device`` field get ``device`` unless ``--set``
    gives one. Raises :class:`BenchError` for unknown names and
    :class:`ParameterError` for bad overrides.
    """
    selected = {"methods": _names(methods, "methods", registry), "datasets": _names(datasets, "datasets", registry)}
    routed = _route(assignments, selected, registry)

    def choices(kind: str, names: list[str]) -> tuple[Choice, ...]:
        out = []
        for name in names:
            cls = registry.get(kind, name)
            overrides = routed.get(name, {})
            values = dict(overrides)
            if kind == "methods" and "device" in {f.name for f in fields(cls.Params)}:
                values = {"device": device, **values}
            out.append(Choice(cls, _resolve(cls, profile, values), overrides))
        return tuple(out)

    problem_values = {**PROBLEM_PROFILES.get(profile, {}), **routed.get(PROBLEM, {})}
    problem = make_params(ProblemParams, problem_values, owner=PROBLEM)
    return Plan(
        methods=choices("methods", selected["methods"]),
        datasets=choices("datasets", selected["datasets"]),
        metrics=choices("metrics", registry.names("metrics")),
        profile=profile,
        views=views,
        binning=problem.binning,
    )


# --------------------------------------------------------------------- one job
def check_reconstruction(recon: Any, problem: Problem) -> None:
    """Raise ValueError unless ``recon`` holds finite volumes (instants, nz, ny, nx) on the eval grid."""
    if not isinstance(recon, Reconstruction):
        raise ValueError(f"reconstruct() returned {type(recon).__name__}, not a bench.problem.Reconstruction")
    volumes = recon.volumes
    expected = (problem.n_instants, *problem.eval_grid.shape)
    if not isinstance(volumes, np.ndarray) or volumes.shape != expected:
        shape = getattr(volumes, "shape", type(volumes).__name__)
        raise ValueError(f"volumes have shape {shape}; expected {expected} (instants, nz, ny, nx) as a numpy array")
    bad = int(np.count_nonzero(~np.isfinite(volumes)))
    if bad:
        raise ValueError(f"volumes hold {bad} NaN or infinite voxels of {volumes.size}")


@contextmanager
def _method_bar(label: str, enabled: bool) -> Iterator[Callable[[int, int], None]]:
    """A tqdm bar driven by a method's ``progress(done, total)`` callback."""
    bar = tqdm(desc=label, leave=False, disable=not enabled, unit="it", dynamic_ncols=True)

    def update(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        yield update
    finally:
        bar.close()


def metric_instances(plan: Plan) -> list[Any]:
    """One instance of every metric of the plan, with its resolved parameters."""
    return [choice.cls(choice.params) for choice in plan.metrics]


def _normalisation(metrics: list[Any]) -> str:
    """The normalisation of every metric, or ``name:method`` pairs when they differ."""
    used = {m.name: getattr(m.params, "normalisation", None) for m in metrics}
    used = {name: method for name, method in used.items() if method is not None}
    if len(set(used.values())) <= 1:
        return next(iter(used.values()), "")
    return ",".join(f"{name}:{method}" for name, method in sorted(used.items()))


def score_instant(volume: np.ndarray, truth: np.ndarray | None, problem: Problem, instant: int,
                  metrics: list[Any]) -> tuple[dict[str, float], pd.DataFrame]:
    """Every metric's values for one instant, and the beamlet profiles stored as an artifact.

    Metrics of normalised volumes share one :func:`normalise_pair` per
    normalisation. A metric that raises gives a RuntimeError naming it.
    """
    pairs: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def pair(method: str) -> tuple[np.ndarray, np.ndarray]:
        if method not in pairs:
            pairs[method] = normalise_pair(volume, truth if truth is not None else volume, method)
        return pairs[method]

    values: dict[str, float] = {}
    for metric in metrics:
        if metric.scope != "instant" or (truth is None and metric.needs_ground_truth):
            continue
        try:
            if isinstance(metric, NormalisedMetric):
                values.update(metric.compare(*pair(metric.params.normalisation), problem, instant))
            else:
                values.update(metric.compute(volume, truth, problem, instant))
        except Exception as exc:
            raise RuntimeError(f"metric {metric.name}: {type(exc).__name__}: {exc}") from exc
    v, t = pair(PROFILE_NORMALISATION)
    profiles = beamlet_profiles(v, t if truth is not None else None, problem, instant)
    return values, profiles.assign(instant=instant, normalisation=PROFILE_NORMALISATION)


@dataclass
class JobResult:
    """What one job produced: job-level columns, metric values and profiles per instant, the traceback."""

    columns: dict[str, Any]
    values: list[dict[str, float]]
    profiles: pd.DataFrame | None
    recon: Reconstruction | None
    trace: str
    velocity: pd.DataFrame | None = None


def score_pair(volumes: np.ndarray, problem: Problem, metrics: list[Any]) -> tuple[dict[str, float], pd.DataFrame | None]:
    """The job-level values of the ``scope = "pair"`` metrics (velocity) and their tables."""
    values: dict[str, float] = {}
    tables = []
    for metric in metrics:
        if metric.scope != "pair" or (problem.ground_truth is None and metric.needs_ground_truth):
            continue
        try:
            found, table = metric.compute_pair(volumes, problem)
        except Exception as exc:
            raise RuntimeError(f"metric {metric.name}: {type(exc).__name__}: {exc}") from exc
        values.update(found)
        if table is not None and len(table):
            tables.append(table.assign(metric=metric.name))
    return values, pd.concat(tables, ignore_index=True) if tables else None


def run_job(job: Job, problem: Problem, metrics: list[Any], *, progress: bool = True) -> JobResult:
    """Reconstruct and score one job.

    A method or metric that raises, or volumes of the wrong shape or with
    NaN/inf, give status ``failed`` (``recon`` None, the error in
    ``columns["error"]``, the traceback in ``trace``); KeyboardInterrupt
    passes through.
    """
    recon: Reconstruction | None = None
    error = trace = ""
    values: list[dict[str, float]] = [{} for _ in range(problem.n_instants)]
    profiles = velocity = None
    with ResourceMeter(job.device) as meter, _method_bar(f"{job.method.name} on {job.dataset.name}", progress) as bar:
        try:
            recon = job.method.cls(job.method.params).reconstruct(problem, progress=bar)
            check_reconstruction(recon, problem)
        except Exception as exc:
            error, trace = f"{type(exc).__name__}: {exc}", traceback.format_exc()
    if not error:
        truth = problem.ground_truth
        try:
            scored = [score_instant(recon.volumes[i], truth[i] if truth is not None else None, problem, i, metrics)
                      for i in range(problem.n_instants)]
            pair_values, velocity = score_pair(recon.volumes, problem, metrics)
            values = [{**v, **pair_values} for v, _ in scored]
            profiles = pd.concat([p for _, p in scored], ignore_index=True)
        except RuntimeError as exc:
            error, trace = str(exc), traceback.format_exc()
    ok = not error
    device = str(recon.device) if ok else job.device
    columns = {
        "status": "ok" if ok else "failed",
        "error": error,
        "wall_s": meter.wall_s,
        "cpu_s": meter.cpu_s,
        "peak_mem_mb": meter.peak_mem_mb,
        "peak_gpu_mem_mb": meter.peak_gpu_mem_mb,
        "iterations": int(recon.iterations) if ok else 0,
        "threads": meter.threads,
        "device": device,
        "git_commit": git_commit(),
        "machine": machine(device),
        "timestamp": now_iso(),
    }
    return JobResult(columns, values, profiles if ok else None, recon if ok else None, trace,
                     velocity if ok else None)


def store_job(store: ResultStore, plan: Plan, job: Job, problem: Problem, dataset_path: Path,
              metrics: list[Any], progress: bool, extra: Mapping[str, Any] | None = None) -> None:
    """Run one job, write its artifacts and then its rows (``extra`` columns added to each row)."""
    result = run_job(job, problem, metrics, progress=progress)
    store.write_artifacts(
        job.key,
        volumes=result.recon.volumes if result.recon is not None else None,
        truth=problem.ground_truth,
        grid=problem.eval_grid,
        times_s=problem.times_s,
        tables={
            "history": result.recon.history if result.recon is not None else None,
            "profiles": result.profiles,
            "velocity": result.velocity,
        },
        error=result.trace,
    )
    shared = {
        "run_id": plan.run_id,
        "job_key": job.key,
        "method": job.method.name,
        "params": job.method.params_json,
        "dataset": job.dataset.name,
        "dataset_params": job.dataset.params_json,
        "dataset_key": job.dataset.key,
        "dataset_path": str(dataset_path),
        "profile": plan.profile,
        "views": ",".join(map(str, plan.views)) if plan.views is not None else "all",
        "binning": plan.binning,
        "normalisation": _normalisation(metrics),
        "metric_params": json.dumps({m.name: params_dict(m.params) for m in metrics}, sort_keys=True),
        **(extra or {}),
    }
    rows = [
        {**shared, "instant": i, "t_s": float(problem.times_s[i]), **result.values[i], **result.columns}
        for i in range(problem.n_instants)
    ]
    store.write_job(job.key, rows)


# --------------------------------------------------------------------- a run
@dataclass
class RunOutcome:
    """What :func:`run` did: the run folder, the job keys computed and skipped, the plan's rows."""

    run_dir: Path
    results_path: Path
    computed: list[str]
    skipped: list[str]
    table: pd.DataFrame

    @property
    def failed(self) -> bool:
        return bool(len(self.table)) and bool((self.table["status"] != "ok").any())


def _dataset_store() -> Any:
    return importlib.import_module("bench.dataset_store")


def run(
    plan: Plan,
    *,
    out: Path,
    data_root: Path,
    progress: bool = True,
    ensure_dataset: Callable[..., Path] | None = None,
    load_problem: Callable[..., Problem] | None = None,
) -> RunOutcome:
    """Run every job of ``plan`` not yet stored under ``out/<run-id>/``.

    ``ensure_dataset(name, *, root, overrides, profile, progress) -> Path``
    and ``load_problem(path, *, views, binning) -> Problem`` default to
    :mod:`bench.dataset_store`.
    """
    ensure_dataset = ensure_dataset or _dataset_store().ensure_dataset
    load_problem = load_problem or _dataset_store().load_problem
    store = ResultStore.open(Path(out) / plan.run_id, inputs=plan.inputs())
    metrics = metric_instances(plan)
    jobs = plan.jobs()
    skipped = [job.key for job in jobs if store.job_status(job.key) == "ok"]
    computed: list[str] = []
    with tqdm(total=len(jobs), initial=len(skipped), desc="jobs", unit="job", disable=not progress,
              dynamic_ncols=True) as bar:
        for dataset in plan.datasets:
            pending = [job for job in jobs if job.dataset is dataset and job.key not in skipped]
            if not pending:
                continue
            path = ensure_dataset(dataset.name, root=Path(data_root), overrides=dict(dataset.overrides),
                                  profile=plan.profile, progress=progress)
            problem = load_problem(path, views=plan.views, binning=plan.binning)
            for job in pending:
                bar.set_postfix_str(f"{job.method.name} on {dataset.name}")
                store_job(store, plan, job, problem, Path(path), metrics, progress)
                computed.append(job.key)
                bar.update()
    results_path = store.rebuild()
    table = store.read()
    keys = [job.key for job in jobs]
    table = table[table["job_key"].isin(keys)].reset_index(drop=True) if len(table) else table
    return RunOutcome(store.run_dir, results_path, computed, skipped, table)


def summary(table: pd.DataFrame) -> str:
    """A readable table of the main columns, then one line per failed job."""
    if not len(table):
        return "no results"
    shown = table[[c for c in SUMMARY_COLUMNS if c in table.columns]]
    text = shown.to_string(index=False, float_format=lambda v: f"{v:.4g}")
    failed = table[table["status"] != "ok"].drop_duplicates("job_key")
    for row in failed.itertuples():
        text += f"\nfailed: {row.method} on {row.dataset}: {row.error}"
    return text


def cli_run(args: argparse.Namespace) -> int:
    """``python -m bench run``: 0 when every job succeeded, 1 when any failed."""
    registry = plugin_registry.default_registry()
    plan = make_plan(
        registry,
        methods=args.methods,
        datasets=args.datasets,
        profile=args.profile,
        assignments=args.set,
        views=parse_views(args.views),
        device=args.device,
    )
    outcome = run(plan, out=args.out, data_root=args.data, progress=not args.quiet)
    print(f"run {plan.run_id}: {len(outcome.computed)} job(s) computed, {len(outcome.skipped)} already stored")
    print(summary(outcome.table))
    print(f"results: {outcome.results_path}")
    if getattr(args, "report", False):
        from bench import report

        report.cli_report(str(outcome.run_dir), results_root=Path(args.out), out=None, progress=not args.quiet)
    return 1 if outcome.failed else 0
