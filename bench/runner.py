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
import json
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Mapping

import pandas as pd
from tqdm.auto import tqdm

from bench import registry as plugin_registry
from bench.columns import Column
from bench.errors import BenchError, ParameterError
from bench.geometry import parse_views
from bench.jobs import Pending, execute_jobs
from bench.leaderboard import leaderboard_text
from bench.params import make_params, params_dict, parse_assignments
from bench.results import ResultStore

PROBLEM = "problem"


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


# --------------------------------------------------------------------- a run
@dataclass
class RunOutcome:
    """What :func:`run` did: the run folder, the job keys computed and skipped, the plan's rows and columns."""

    run_dir: Path
    results_path: Path
    computed: list[str]
    skipped: list[str]
    table: pd.DataFrame
    columns: tuple[Column, ...] = ()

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

    ``ensure_dataset(name, *, root, overrides, profile, progress) -> Path``
    and ``load_case(path, *, views, binning) -> (Problem, Truth)`` default to
    :mod:`bench.dataset_store`.
    """
    store = ResultStore.open(Path(out) / plan.run_id, inputs=plan.inputs())
    all_jobs = plan.jobs()
    skipped = [job.key for job in all_jobs if store.job_status(job.key) == "ok"]
    pending = [Pending(plan, job) for job in all_jobs if job.key not in skipped]
    computed: list[str] = []
    with tqdm(total=len(all_jobs), initial=len(skipped), desc="jobs", unit="job", disable=not progress,
              dynamic_ncols=True) as bar:
        def done(key: str) -> None:
            computed.append(key)
            bar.update()

        execute_jobs(store, pending, data_root=Path(data_root), workers=workers, progress=progress,
                     ensure_dataset=ensure_dataset, load_case=load_case, on_done=done)
    results_path = store.rebuild()
    table = store.read()
    keys = [job.key for job in all_jobs]
    table = table[table["job_key"].isin(keys)].reset_index(drop=True) if len(table) else table
    return RunOutcome(store.run_dir, results_path, computed, skipped, table, store.read_columns())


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
    )
    outcome = run(plan, out=args.out, data_root=args.data, progress=not args.quiet,
                  workers=getattr(args, "workers", 1))
    print(f"run {plan.run_id}: {len(outcome.computed)} job(s) computed, {len(outcome.skipped)} already stored")
    print(leaderboard_text(outcome.table, outcome.columns))
    print(f"results: {outcome.results_path}")
    return (1 if outcome.failed else 0), outcome.run_dir
