"""The run loop: every (method, dataset) job → metrics per instant → the results store.

``python -m bench run`` resolves a :class:`Plan` (plug-ins and their
parameters for a profile, ``--set plugin.key=value`` overrides, the view
subset, the image binning and the calibration), names the run after a hash
of those inputs and runs each job not yet stored. A job is keyed by a hash
of its method, resolved parameters, dataset, views, binning, device,
calibration, metric parameters and code version (the source files of the
engine and of its plug-ins): repeating a command computes nothing, a job
any earlier run under the same results folder computed is reused (the job
cache, :mod:`bench.results`), an interrupted run resumes with the first
unfinished job, and a job stored as failed is tried again.

The pseudo plug-in ``problem`` holds what the runner itself sets up:
``problem.binning`` is the pixel binning of the elemental images (quick
profile 4, paper 1), e.g. ``--set problem.binning=2``.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import inspect
import json
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Mapping

import pandas as pd
from tqdm.auto import tqdm

from bench import registry as plugin_registry
from bench.agreement import AGREEMENT_FILE, TRUTH, agreement_text, write_agreement
from bench.columns import Column
from bench.errors import BenchError, ParameterError
from bench.files import file_hash, writable_dir
from bench.geometry import FIMicGeometry, parse_views
from bench.jobs import Pending, execute_jobs
from bench.leaderboard import leaderboard_text
from bench.params import make_params, params_dict, parse_assignments
from bench.presets import with_preset
from bench.recording import recording_plugin, recordings
from bench.results import ResultStore, job_cache

PROBLEM = "problem"
ENGINE = Path(__file__).resolve().parent
# Engine modules that only present results or drive runs without changing a job's rows (the comparison
# between jobs, the thesis reproduction, timeit): left out of the code version, so editing them recomputes nothing.
PRESENTATION = ("agreement.py", "cli.py", "leaderboard.py", "report.py", "report_figures.py", "reproduce.py",
                "study.py", "sweep.py", "timing.py")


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


@functools.lru_cache(maxsize=None)
def _source_hash(path: Path) -> str:
    return file_hash(path)


@functools.lru_cache(maxsize=1)
def engine_version() -> str:
    """Hash (12 hex digits) of the engine's source files (``bench/**/*.py`` but :data:`PRESENTATION`)."""
    files = sorted(p for p in ENGINE.rglob("*.py") if p.name not in PRESENTATION)
    return digest({str(p.relative_to(ENGINE)): _source_hash(p) for p in files})


def plugin_version(cls: type) -> str:
    """Hash of a plug-in's source file (its qualified name when it has none)."""
    try:
        source = inspect.getsourcefile(cls)
    except TypeError:
        source = None
    return _source_hash(Path(source)) if source else f"{cls.__module__}.{cls.__qualname__}"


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
    """One (method, dataset) pair of a plan, scored by ``metrics``."""

    method: Choice
    dataset: Choice
    views: tuple[int, ...] | None
    binning: int
    metrics: tuple[Choice, ...]
    calibration_hash: str

    @property
    def device(self) -> str:
        """The method's ``device`` parameter, or ``cpu`` for methods without one."""
        return str(getattr(self.method.params, "device", "cpu"))

    @property
    def code_version(self) -> str:
        """Hash of the source files that decide this job's rows: the engine, its method, dataset and metrics."""
        plugins = [self.method, self.dataset, *sorted(self.metrics, key=lambda c: c.name)]
        return digest([engine_version(), *(plugin_version(c.cls) for c in plugins)])

    @property
    def key(self) -> str:
        """``<method>-<dataset>-<hash>`` of method, resolved params, dataset key, views, binning, device,
        calibration, metric parameters and code version."""
        inputs = {
            "method": self.method.name,
            "params": self.method.params_dict,
            "dataset": self.dataset.key,
            "views": list(self.views) if self.views is not None else None,
            "binning": self.binning,
            "device": self.device,
            "calibration": self.calibration_hash,
            "metrics": {c.name: c.params_dict for c in self.metrics},
            "code": self.code_version,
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
    calibration: str = ""
    """The calibration file rendering the datasets and handed to the methods ("": thesis Table 2.1)."""
    calibration_hash: str = ""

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
            "calibration": self.calibration_hash,
            "code": sorted(job.code_version for job in self.jobs()),
        }

    @property
    def run_id(self) -> str:
        return f"{self.profile}-{digest(self.inputs())}"

    def jobs(self) -> list[Job]:
        """Dataset-major, so each dataset's problem is loaded once."""
        return [Job(m, d, self.views, self.binning, self.metrics, self.calibration_hash)
                for d in self.datasets for m in self.methods]


# --------------------------------------------------------------------- planning
def _names(text: str | None, kind: str, registry: plugin_registry.Registry) -> list[str]:
    if text is None:
        names = registry.names(kind)
    else:
        names = list(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    if not names:
        raise BenchError(f"no {kind} selected; available: {', '.join(registry.names(kind)) or 'none'}")
    return names


def _plugin(kind: str, name: str, registry: plugin_registry.Registry, data_root: Path | None) -> type:
    """The registered plug-in ``name``; for datasets also a recording imported under ``data_root``."""
    if kind != "datasets" or name in registry.plugins[kind] or data_root is None:
        return registry.get(kind, name)
    recorded = recording_plugin(name, data_root)
    if recorded is None:
        imported = recordings(data_root)
        raise BenchError(f"unknown dataset {name!r}; available: {', '.join(registry.names(kind))}"
                         + (f"; recordings imported in {data_root}: {', '.join(imported)}" if imported else
                            f"; no recording is imported in {data_root} (python -m bench datasets import)"))
    return recorded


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
    calibration: Path | None = None,
    data_root: Path | None = None,
    imaging: str | None = None,
) -> Plan:
    """Resolve names and parameters; every metric of ``registry`` is computed.

    ``methods``/``datasets`` are comma-separated names (None: all registered);
    a dataset name may be a recording imported under ``data_root``. Methods
    whose ``Params`` have a ``device`` field get ``device`` unless ``--set``
    gives one. ``calibration`` is a calibration CSV (None: thesis Table
    2.1); ``views`` must be used lenses of it, each once. ``imaging`` is the
    imaging preset of every dataset with one whose overrides choose none
    (None: the plug-ins' defaults). Raises
    :class:`BenchError` for unknown names, bad views or calibration and
    :class:`ParameterError` for bad overrides.
    """
    geometry = FIMicGeometry.from_csv(calibration) if calibration is not None else FIMicGeometry.default()
    geometry.subset(views)
    selected = {"methods": _names(methods, "methods", registry), "datasets": _names(datasets, "datasets", registry)}
    classes = {(kind, name): _plugin(kind, name, registry, data_root)
               for kind, names in {**selected, "metrics": registry.names("metrics")}.items() for name in names}
    routed = _route(assignments, selected, registry)

    def choices(kind: str, names: list[str]) -> tuple[Choice, ...]:
        out = []
        for name in names:
            cls = classes[(kind, name)]
            overrides = routed.get(name, {})
            if kind == "datasets":
                overrides = with_preset(cls, overrides, imaging)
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
        calibration=str(Path(calibration).resolve()) if calibration is not None else "",
        calibration_hash=file_hash(Path(calibration)) if calibration is not None else "",
    )


# --------------------------------------------------------------------- a run
@dataclass
class RunOutcome:
    """What :func:`run` did: the run folder, the job keys computed here, reused from the job cache (computed
    by another run) and skipped (already in the run folder), the plan's rows and columns."""

    run_dir: Path
    results_path: Path
    computed: list[str]
    skipped: list[str]
    table: pd.DataFrame
    columns: tuple[Column, ...] = ()
    reused: list[str] = field(default_factory=list)

    @property
    def failed(self) -> bool:
        return bool(len(self.table)) and bool((self.table["status"] != "ok").any())


def run(
    plan: Plan,
    *,
    out: Path,
    data_root: Path,
    progress: bool = True,
    workers: int = 1,
    ensure_dataset: Callable[..., Path] | None = None,
    load_case: Callable[..., Any] | None = None,
) -> RunOutcome:
    """Run every job of ``plan`` not yet stored under ``out/<run-id>/`` (:func:`bench.jobs.execute_jobs`).

    Jobs in the job cache ``out/jobs/`` are linked, not computed; the run
    folder appears with its first finished job. ``ensure_dataset(name, *,
    root, overrides, profile, progress[, calibration]) -> Path`` and
    ``load_case(path, *, views, binning) -> (Problem, Truth)`` default to
    :mod:`bench.dataset_store`.
    """
    out = writable_dir(Path(out), "results folder", "choose another with --out DIR")
    store = ResultStore.open(out / plan.run_id, inputs=plan.inputs())
    all_jobs = plan.jobs()
    skipped = [job.key for job in all_jobs if store.job_status(job.key) == "ok"]
    pending = [Pending(plan, job) for job in all_jobs if job.key not in skipped]
    computed: list[str] = []
    reused: list[str] = []
    with tqdm(total=len(all_jobs), initial=len(skipped), desc="jobs", unit="job", disable=not progress,
              dynamic_ncols=True) as bar:
        def done(key: str, here: bool) -> None:
            (computed if here else reused).append(key)
            bar.update()

        execute_jobs(store, pending, cache=job_cache(out), data_root=Path(data_root), workers=workers,
                     progress=progress, ensure_dataset=ensure_dataset, load_case=load_case, on_done=done)
    results_path = store.rebuild()
    table = store.read()
    keys = [job.key for job in all_jobs]
    table = table[table["job_key"].isin(keys)].reset_index(drop=True) if len(table) else table
    if len(table):
        write_agreement(store.run_dir, table)
    return RunOutcome(store.run_dir, results_path, computed, skipped, table, store.read_columns(), reused)


def cli_run(args: argparse.Namespace) -> tuple[int, Path]:
    """``python -m bench run``: (0 when every job succeeded, 1 when any failed; the run folder)."""
    registry = plugin_registry.default_registry()
    plan = make_plan(
        registry,
        methods=args.methods,
        datasets=args.datasets,
        profile=args.profile,
        assignments=args.set,
        views=parse_views(args.views),
        device=args.device,
        calibration=args.calibration,
        data_root=args.data,
        imaging=args.imaging,
    )
    outcome = run(plan, out=args.out, data_root=args.data, progress=not args.quiet,
                  workers=getattr(args, "workers", 1))
    print(f"run {plan.run_id}: {len(outcome.computed)} job(s) computed, {len(outcome.reused)} reused from "
          f"earlier runs, {len(outcome.skipped)} already stored")
    print(leaderboard_text(outcome.table, outcome.columns))
    agreement = pd.read_csv(outcome.run_dir / AGREEMENT_FILE) if (outcome.run_dir / AGREEMENT_FILE).exists() else None
    if agreement is not None and len(agreement):
        with_truth = set(agreement.loc[agreement["reference"] == TRUTH, "dataset"])
        text = agreement_text(agreement[~agreement["dataset"].isin(with_truth)])
        if text:
            print(text)
    print(f"results: {outcome.results_path}")
    return (1 if outcome.failed else 0), outcome.run_dir
