"""Declarative parameter studies: a TOML file expands into independent benchmark points.

A study file (see ``studies/``) holds::

    title = "Encoding levels × features per level (thesis Fig. 4.1)"
    methods = ["hash"]              # plug-in names
    datasets = ["poiseuille"]
    mode = "grid"                   # "grid": every combination; "one_at_a_time": vary each key alone
    metric = "ssim"                 # value shown in the study table
    instant = 1                     # instant shown in the table (thesis studies use t = 0.1 s)
    rows = "hash.levels"            # table rows; optional "columns" for a 2-D table
    repeat = 3                      # optional: every point 3 times with redrawn seeds (bench.run.repetition)
    repeat_varied = 1               # optional: points that move a key off its [fixed] value, once (default: repeat)

    [fixed]                         # overrides shared by every point
    "hash.iterations" = 4000

    [grid]                          # the swept keys: "views", "time_budget_s" or "<plugin>.<param>"
    "hash.levels" = [4, 8, 12, 16, 20]
    "hash.features" = [1, 2, 4, 8]

``repeat_varied`` lets a costly study put its seeds where the headline is: in
``one_at_a_time`` mode the point whose swept value equals its ``[fixed]``
value (the operating point) runs ``repeat`` times, and every point that moves
a key away from it runs ``repeat_varied`` times.

A ``[profiles.<profile>]`` table replaces, at that ``--profile``, ``repeat``,
``repeat_varied`` and, in its ``fixed`` and ``grid`` tables, values of keys of ``[fixed]`` and
``[grid]`` (e.g. shorter budgets at quick size; an empty list: that key is
not swept at that profile): :meth:`Study.for_profile`.

``time_budget_s`` is the wall-clock budget shared by every method of the
study: it becomes ``<method>.time_budget_s`` of each method that declares
that parameter (the iterative ones); the others (the baselines) run as
they are, once for all budgets (their jobs are identical, so the job
cache computes them once).

Every key names a plug-in of the study (one of its methods or datasets, a
metric, or ``problem``) and one of its parameters; ``rows`` and ``columns``
name swept keys; ``metric`` is a column a metric plug-in declares (or an
engine column such as ``wall_s``); ``instant`` is one of the datasets'
instants; views are used lenses, each once. :func:`load_study` checks what
the file alone decides, :meth:`Study.check_plugins` the plug-in names and
``bench.run.sweep.plan_sweep`` the rest before any job runs; each failure is one
:class:`StudyError` line naming the file.
"""

from __future__ import annotations

import dataclasses
import itertools
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from bench.core.errors import BenchError
from bench.core.geometry import FIMicGeometry, parse_views
from bench.core.params import BUDGET  # the shared key: ``<method>.time_budget_s`` of every method declaring it

TOP_LEVEL_KEYS = {"title", "methods", "datasets", "mode", "metric", "instant", "rows", "columns",
                  "fixed", "grid", "description", "repeat", "repeat_varied", "profiles"}
MODES = ("grid", "one_at_a_time")
PROBLEM = "problem"
BARE_KEYS = ("views", BUDGET)


class StudyError(BenchError):
    """A study file is malformed."""


@dataclass(frozen=True)
class StudyPoint:
    """One independent job of a study: a method on a dataset with overrides and a view subset."""

    method: str
    dataset: str
    overrides: dict[str, Any]
    views: tuple[int, ...] | None = None
    labels: dict[str, Any] = field(default_factory=dict)
    repeat: int = 1


def dataset_instants(params: Any) -> int | None:
    """Instants of a dataset from its parameters: the length of its ``times_*`` tuple (None without one)."""
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if f.name.startswith("times") and isinstance(value, tuple):
            return len(value)
    return None


@dataclass(frozen=True)
class Study:
    """A parsed study file."""

    name: str
    title: str
    methods: tuple[str, ...]
    datasets: tuple[str, ...]
    mode: str
    metric: str
    instant: int
    rows: str
    columns: str | None
    fixed: dict[str, Any]
    grid: dict[str, list[Any]]
    path: Path
    repeat: int = 1
    """Repetitions of every point (:mod:`bench.run.repetition`) that keeps the ``[fixed]`` values."""
    repeat_varied: int | None = None
    """Repetitions of a point that moves a key off its ``[fixed]`` value (None: ``repeat``)."""
    profiles: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per profile: ``repeat``, ``repeat_varied``, and ``fixed`` and ``grid`` tables of values that replace those
    of the same keys (an empty grid list: not swept there)."""

    def for_profile(self, profile: str) -> "Study":
        """The study as it runs at ``profile``: its ``[profiles.<profile>]`` values in place."""
        changes = self.profiles.get(profile, {})
        grid = {key: values for key, values in {**self.grid, **changes.get("grid", {})}.items() if values}
        return dataclasses.replace(self, fixed={**self.fixed, **changes.get("fixed", {})}, grid=grid,
                                   repeat=changes.get("repeat", self.repeat),
                                   repeat_varied=changes.get("repeat_varied", self.repeat_varied))

    def repeats(self, combo: dict[str, Any]) -> int:
        """Repetitions of the point of swept values ``combo``: ``repeat`` where every value is its ``[fixed]``
        value, ``repeat_varied`` (default ``repeat``) where one moves away from it."""
        varied = any(key not in self.fixed or self.fixed[key] != value for key, value in combo.items())
        return self.repeat_varied if varied and self.repeat_varied is not None else self.repeat

    def error(self, text: str) -> StudyError:
        return StudyError(f"study file {self.path}: {text}")

    def combinations(self) -> list[dict[str, Any]]:
        """The swept values of every point, in file order."""
        keys = list(self.grid)
        if self.mode == "grid":
            return [dict(zip(keys, values)) for values in itertools.product(*self.grid.values())]
        points: list[dict[str, Any]] = []
        for key in keys:
            points.extend({key: value} for value in self.grid[key])
        return points

    def points(self, geometry: FIMicGeometry | None = None, metrics: Iterable[str] = (),
               budgeted: Iterable[str] = ()) -> list[StudyPoint]:
        """Every (method, dataset, combination) job, with views parsed and checked against ``geometry``
        (default: thesis Table 2.1). Keys of ``metrics`` reach every point; those of another method do not,
        so one grid can compare methods. ``time_budget_s`` reaches the ``budgeted`` methods (those that declare
        the parameter)."""
        budgeted = set(budgeted)
        out = []
        used = set((geometry or FIMicGeometry.default()).view_numbers)
        shared = {PROBLEM, *metrics}
        for combo in self.combinations():
            values = {**self.fixed, **combo}
            views_text = values.pop("views", None)
            budget = values.pop(BUDGET, None)
            try:
                views = parse_views(views_text) if views_text is not None else None
            except BenchError as exc:
                raise self.error(str(exc)) from None
            if views is not None:
                bad = sorted(set(views) - used)
                if bad or not views:
                    raise self.error(f"view subset {views_text!r} names views {bad} that do not exist; "
                                     f"views are {min(used)}-{max(used)}")
            for method in self.methods:
                for dataset in self.datasets:
                    mine = {k: v for k, v in values.items() if k.split(".", 1)[0] in {method, dataset, *shared}}
                    if budget is not None and method in budgeted:
                        mine.setdefault(f"{method}.{BUDGET}", budget)
                    out.append(StudyPoint(method, dataset, mine, views, labels=dict(combo),
                                          repeat=self.repeats(combo)))
        return out

    def check_plugins(self, known: dict[str, list[str]]) -> None:
        """Every key names a plug-in of this study, a metric or ``problem``; ``known`` lists plug-ins by kind."""
        mine = {"methods": set(self.methods), "datasets": set(self.datasets), "metrics": set(known["metrics"])}
        for key in [*self.fixed, *self.grid]:
            plugin = key.split(".", 1)[0]
            if key in BARE_KEYS or plugin == PROBLEM or any(plugin in names for names in mine.values()):
                continue
            kind = next((k for k, names in known.items() if plugin in names), None)
            if kind is None:
                names = sorted({PROBLEM, *self.methods, *self.datasets, *known["metrics"]})
                raise self.error(f"key {key!r}: no plug-in named {plugin!r}; this study's keys start with one "
                                 f"of {', '.join(names)}")
            raise self.error(f"key {key!r}: {kind[:-1]} {plugin!r} is not in this study (methods: "
                             f"{', '.join(self.methods)}; datasets: {', '.join(self.datasets)}); add it there "
                             "or remove the key")

    def check_metric(self, declared: Iterable[str]) -> None:
        """``metric`` is one of the ``declared`` result columns."""
        names = sorted(set(declared))
        if self.metric not in names:
            raise self.error(f"metric {self.metric!r} is not a result column; choose one of {', '.join(names)}")

    def check_instant(self, dataset: str, instants: int) -> None:
        """``instant`` exists in a dataset of ``instants`` instants."""
        if self.instant >= instants:
            raise self.error(f"instant = {self.instant}, but dataset {dataset} has {instants} instant(s): "
                             f"choose 0-{instants - 1}")


def _names(data: dict[str, Any], key: str, path: Path) -> tuple[str, ...]:
    value = data[key]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) and v for v in value):
        raise StudyError(f"study file {path}: {key!r} must be a non-empty list of names, e.g. {key} = "
                         f"[\"{'sart' if key == 'methods' else 'poiseuille'}\"]")
    return tuple(value)


def _repeat(table: dict[str, Any], where: str, key: str = "repeat", default: int | None = 1) -> int | None:
    """``table``'s ``key`` (``repeat`` or ``repeat_varied``; ``default`` when absent), a whole number ≥ 1;
    StudyError naming ``where`` otherwise."""
    repeat = table.get(key, default)
    if repeat is None:
        return None
    if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
        raise StudyError(f"{where} {key} = {repeat!r} must be a whole number ≥ 1 of repetitions")
    return repeat


def load_study(path: str | Path) -> Study:
    """Read and validate a study TOML file (what the file alone decides; see the module docstring)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise StudyError(f"study file {path} does not exist; studies are in studies/") from None
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(f"study file {path} is not valid TOML: {exc}") from None
    unknown = sorted(set(data) - TOP_LEVEL_KEYS)
    if unknown:
        raise StudyError(f"study file {path}: unknown key(s) {unknown}; allowed: {sorted(TOP_LEVEL_KEYS)}")
    for required in ("methods", "datasets", "grid"):
        if required not in data:
            raise StudyError(f"study file {path}: missing {required!r}")
    grid = data["grid"]
    if not isinstance(grid, dict) or not grid or any(not isinstance(v, list) or not v for v in grid.values()):
        raise StudyError(f"study file {path}: [grid] is empty; give each swept key a non-empty list")
    mode = data.get("mode", "grid")
    if mode not in MODES:
        raise StudyError(f"study file {path}: mode {mode!r} is not one of {MODES}")
    methods, datasets = _names(data, "methods", path), _names(data, "datasets", path)
    fixed = data.get("fixed", {})
    for key in [*grid, *fixed]:
        if key not in BARE_KEYS and "." not in key:
            raise StudyError(f"study file {path}: key {key!r} must be one of {', '.join(BARE_KEYS)} or "
                             "'<plugin>.<param>'")
    instant = data.get("instant", 0)
    if isinstance(instant, bool) or not isinstance(instant, int) or instant < 0:
        raise StudyError(f"study file {path}: instant = {instant!r} must be an instant number 0, 1, ...")
    rows, columns = data.get("rows", next(iter(grid))), data.get("columns")
    for option, key in (("rows", rows), ("columns", columns)):
        if key is not None and key not in grid:
            raise StudyError(f"study file {path}: {option} = {key!r} is not a key of [grid]; choose one of "
                             f"{', '.join(repr(k) for k in grid)}")
    repeat = _repeat(data, f"study file {path}:")
    repeat_varied = _repeat(data, f"study file {path}:", "repeat_varied", None)
    profiles = data.get("profiles", {})
    if not isinstance(profiles, dict) or not all(isinstance(v, dict) for v in profiles.values()):
        raise StudyError(f"study file {path}: [profiles] holds one table per profile, e.g. [profiles.quick]")
    for profile, changes in profiles.items():
        where = f"study file {path}: [profiles.{profile}]"
        unknown = sorted(set(changes) - {"repeat", "repeat_varied", "fixed", "grid"})
        if unknown:
            raise StudyError(f"{where} has {unknown}; it may hold repeat, repeat_varied, "
                             f"[profiles.{profile}.fixed] and [profiles.{profile}.grid]")
        _repeat(changes, where)
        _repeat(changes, where, "repeat_varied", None)
        for table, known in (("fixed", fixed), ("grid", grid)):
            for key, value in changes.get(table, {}).items():
                if key not in known:
                    raise StudyError(f"{where} {table}: {key!r} is not a key of [{table}]; a profile replaces "
                                     "values, it adds no keys")
                if table == "grid" and not isinstance(value, list):
                    raise StudyError(f"{where} grid: {key!r} must be a list (an empty one: not swept at {profile})")
        kept = [key for key in grid if changes.get("grid", {}).get(key, grid[key])]
        for option, key in (("rows", rows), ("columns", columns)):
            if key is not None and key not in kept:
                raise StudyError(f"{where} grid: an empty list removes {option} = {key!r}; keep its values")
    if columns is not None and columns == rows:
        raise StudyError(f"study file {path}: rows and columns are both {rows!r}; give columns another key")
    return Study(
        name=path.stem,
        title=str(data.get("title", path.stem)),
        methods=methods,
        datasets=datasets,
        mode=mode,
        metric=str(data.get("metric", "ssim")),
        instant=instant,
        rows=str(rows),
        columns=columns,
        fixed=dict(fixed),
        grid={k: list(v) for k, v in grid.items()},
        path=path,
        repeat=repeat,
        repeat_varied=repeat_varied,
        profiles={k: dict(v) for k, v in profiles.items()},
    )
