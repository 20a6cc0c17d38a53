"""Declarative parameter studies: a TOML file expands into independent benchmark points.

A study file (see ``studies/``) holds::

    title = "Encoding levels × features per level (thesis Fig. 4.1)"
    methods = ["hash"]              # plug-in names
    datasets = ["poiseuille"]
    mode = "grid"                   # "grid": every combination; "one_at_a_time": vary each key alone
    metric = "ssim"                 # value shown in the study table
    instant = 1                     # instant shown in the table (thesis studies use t = 0.1 s)
    rows = "hash.levels"            # table rows; optional "columns" for a 2-D table

    [fixed]                         # overrides shared by every point
    "hash.iterations" = 4000

    [grid]                          # the swept keys: "views", or "<plugin>.<param>"
    "hash.levels" = [4, 8, 12, 16, 20]
    "hash.features" = [1, 2, 4, 8]

Keys are checked against the plug-ins' parameters when the study is expanded.
"""

from __future__ import annotations

import itertools
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.errors import BenchError
from bench.geometry import FIMicGeometry, parse_views

TOP_LEVEL_KEYS = {"title", "methods", "datasets", "mode", "metric", "instant", "rows", "columns",
                  "fixed", "grid", "description"}
MODES = ("grid", "one_at_a_time")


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

    def combinations(self) -> list[dict[str, Any]]:
        """The swept values of every point, in file order."""
        keys = list(self.grid)
        if self.mode == "grid":
            return [dict(zip(keys, values)) for values in itertools.product(*self.grid.values())]
        points: list[dict[str, Any]] = []
        for key in keys:
            points.extend({key: value} for value in self.grid[key])
        return points

    def points(self) -> list[StudyPoint]:
        """Every (method, dataset, combination) job, with views parsed and checked."""
        out = []
        used = set(FIMicGeometry.default().view_numbers)
        for combo in self.combinations():
            values = {**self.fixed, **combo}
            views_text = values.pop("views", None)
            views = parse_views(views_text) if views_text is not None else None
            if views is not None:
                bad = sorted(set(views) - used)
                if bad or not views:
                    raise StudyError(f"study {self.name}: view subset {views_text!r} names views {bad} "
                                     f"that do not exist; views are 1-19")
            for method in self.methods:
                for dataset in self.datasets:
                    # Keys of other methods are dropped, so one grid can compare methods.
                    mine = {k: v for k, v in values.items()
                            if k.split(".", 1)[0] in (method, dataset, "problem")}
                    out.append(StudyPoint(method, dataset, mine, views, labels=dict(combo)))
        return out


def load_study(path: str | Path) -> Study:
    """Read and validate a study TOML file."""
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
    methods = tuple(data["methods"])
    datasets = tuple(data["datasets"])
    if not methods or not datasets:
        raise StudyError(f"study file {path}: 'methods' and 'datasets' need at least one name")
    for key in [*grid, *data.get("fixed", {})]:
        if key != "views" and "." not in key:
            raise StudyError(f"study file {path}: key {key!r} must be 'views' or '<plugin>.<param>'")
    first = next(iter(grid))
    return Study(
        name=path.stem,
        title=str(data.get("title", path.stem)),
        methods=methods,
        datasets=datasets,
        mode=mode,
        metric=str(data.get("metric", "ssim")),
        instant=int(data.get("instant", 0)),
        rows=str(data.get("rows", first)),
        columns=data.get("columns"),
        fixed=dict(data.get("fixed", {})),
        grid={k: list(v) for k, v in grid.items()},
    )
