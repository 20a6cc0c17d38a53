"""A run's plan: the plug-ins and parameters of every (method, dataset) job, and the job keys.

``python -m bench run`` resolves a :class:`Plan` (plug-ins and their
parameters for a profile, ``--set plugin.key=value`` overrides, the view
subset, the image binning and the calibration). A job is keyed by a hash
of its method, resolved parameters, dataset, views, binning, device,
calibration, metric parameters and code version (the source files of the
engine and of its plug-ins, :func:`engine_version`).

The pseudo plug-in ``problem`` holds what the runner itself sets up:
``problem.binning`` is the pixel binning of the elemental images (quick
profile 4, paper 1), e.g. ``--set problem.binning=2``.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import json
import re
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Mapping

from bench.core import registry as plugin_registry
from bench.core.errors import BenchError, ParameterError
from bench.core.files import file_hash
from bench.core.geometry import FIMicGeometry, parse_views
from bench.core.params import make_params, params_dict, parse_assignments
from bench.run import repetition
from bench.simulation.presets import with_preset
from bench.store.recording import recording_plugin, recordings


PROBLEM = plugin_registry.PROBLEM
ENGINE = Path(__file__).resolve().parent.parent
# Engine modules that only present results or drive runs without changing a job's rows (the comparison
# between jobs, the thesis reproduction, timeit): left out of the code version, so editing them recomputes nothing.
PRESENTATION = ("cli.py", "report/", "scoring/agreement.py", "run/reproduce.py", "run/study.py", "run/sweep.py",
                "run/timing.py")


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
    files = sorted(p.relative_to(ENGINE).as_posix() for p in ENGINE.rglob("*.py"))
    kept = [f for f in files if not f.startswith(PRESENTATION)]
    return digest({f: _source_hash(ENGINE / f) for f in kept})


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

    def reseeded(self, names: tuple[str, ...], repeat: int) -> "Choice":
        """This choice in repetition ``repeat`` (:mod:`bench.run.repetition`): its seeds among ``names`` moved,
        and kept as overrides so a worker resolves the same parameters; itself for repetition 0."""
        seeds = repetition.reseeded(self.params, names, repeat)
        if not seeds:
            return self
        return Choice(self.cls, replace(self.params, **seeds),
                      {**self.overrides, **{k: str(v) for k, v in seeds.items()}})


@dataclass(frozen=True)
class Job:
    """One (method, dataset) pair of a plan, scored by ``metrics``."""

    method: Choice
    dataset: Choice
    views: tuple[int, ...] | None
    binning: int
    metrics: tuple[Choice, ...]
    calibration_hash: str
    repeat: int = 0
    """The repetition (0, 1, ...) of its run: not part of the key, which the repetition's seeds change."""

    @property
    def seeds(self) -> str:
        """The ``--set`` lines of the seeds this job used (dataset noise and calibration, the method's)."""
        return " ".join([
            *repetition.seed_assignments(self.dataset.name, self.dataset.params, repetition.DATASET_SEEDS),
            *repetition.seed_assignments(self.method.name, self.method.params, repetition.METHOD_SEEDS)])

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
    repeat: int = 1
    """Repetitions of every job (:mod:`bench.run.repetition`); 1: each job once."""

    @property
    def view_numbers(self) -> list[int]:
        """Every view of the calibration the run uses (what ``views = all`` means), before any subset."""
        geometry = FIMicGeometry.from_csv(self.calibration) if self.calibration else FIMicGeometry.default()
        return list(geometry.view_numbers)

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
            **({"repeat": self.repeat} if self.repeat > 1 else {}),  # a single run keeps its run id
        }

    @property
    def run_id(self) -> str:
        return f"{self.profile}-{digest(self.inputs())}"

    def jobs(self) -> list[Job]:
        """Repetition-major, then dataset-major, so each dataset's problem is loaded once."""
        jobs = []
        for r in range(self.repeat):
            methods = [m.reseeded(repetition.METHOD_SEEDS, r) for m in self.methods]
            datasets = [d.reseeded(repetition.DATASET_SEEDS, r) for d in self.datasets]
            jobs += [Job(m, d, self.views, self.binning, self.metrics, self.calibration_hash, r)
                     for d in datasets for m in methods]
        return jobs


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


def _check_method_views(methods: tuple[Choice, ...], geometry: FIMicGeometry) -> None:
    """A :class:`ParameterError` when a method's ``views`` parameter names views the run does not have."""
    for choice in methods:
        text = getattr(choice.params, "views", None)
        chosen = parse_views(text) if isinstance(text, str) else None
        missing = [n for n in chosen or () if n not in geometry.view_numbers]
        if missing:
            raise ParameterError(f"{choice.name}.views={text} names view(s) {missing} that this run does not have "
                                 f"(views {list(geometry.view_numbers)}); add them to --views or give "
                                 f"--set {choice.name}.views={geometry.central_view}")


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
    repeat: int = 1,
) -> Plan:
    """Resolve names and parameters; every metric of ``registry`` is computed.

    ``methods``/``datasets`` are comma-separated names (None: all registered);
    a dataset name may be a recording imported under ``data_root``. Methods
    whose ``Params`` have a ``device`` field get ``device`` unless ``--set``
    gives one. ``calibration`` is a calibration CSV (None: thesis Table
    2.1); ``views`` must be used lenses of it, each once. ``imaging`` is the
    imaging preset of every dataset with one whose overrides choose none
    (None: the plug-ins' defaults). ``repeat`` runs every job that many times,
    each repetition with its own seeds (:mod:`bench.run.repetition`). Raises
    :class:`BenchError` for unknown names, bad views, calibration or
    repetitions (a recording cannot be repeated) and :class:`ParameterError`
    for bad overrides.
    """
    repetition.check_repeat(repeat)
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

    method_choices = choices("methods", selected["methods"])
    _check_method_views(method_choices, geometry.subset(views))
    problem_values = {**PROBLEM_PROFILES.get(profile, {}), **routed.get(PROBLEM, {})}
    problem = make_params(ProblemParams, problem_values, owner=PROBLEM)
    dataset_choices = choices("datasets", selected["datasets"])
    for choice in dataset_choices:
        repetition.check_repeatable(choice.name, choice.params, repeat)
    return Plan(
        methods=method_choices,
        datasets=dataset_choices,
        metrics=choices("metrics", registry.names("metrics")),
        profile=profile,
        views=views,
        binning=problem.binning,
        calibration=str(Path(calibration).resolve()) if calibration is not None else "",
        calibration_hash=file_hash(Path(calibration)) if calibration is not None else "",
        repeat=repeat,
    )
