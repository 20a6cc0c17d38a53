"""Declared result columns: what a metric (or the engine) writes, and how to read it.

Every metric declares its output columns as :class:`Column` values: name,
label, unit, which direction is better and the scope of one value (per
instant, per pair of instants, per job). The runner checks each value a
metric returns against its declaration; the CLI summary, the leaderboard and
the report render whatever is declared, so no metric name is written by hand
outside its plug-in file.
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass
from typing import Any, Iterable, Mapping

from bench.core.errors import ParameterError

SCOPES = ("instant", "pair", "job")
BETTER = ("higher", "lower", "none")
SHORT_LABEL = 10  # characters
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_.+-]*$")


@dataclass(frozen=True)
class Column:
    """One declared output column.

    ``better`` is ``"higher"``, ``"lower"`` or ``"none"`` (informative only);
    ``scope`` is ``"instant"`` (one value per instant), ``"pair"`` (one per
    pair of instants, e.g. velocity) or ``"job"`` (time, memory).
    ``headline`` columns appear in the leaderboard; ``nan_ok`` columns may be
    NaN where the quantity is undefined (a beamlet end outside the volume),
    any other NaN is a metric error. ``digits`` is a format spec for display;
    ``short`` a label of at most :data:`SHORT_LABEL` characters for the terminal
    leaderboard (default: the label).
    """

    name: str
    label: str
    unit: str = ""
    better: str = "none"
    scope: str = "instant"
    headline: bool = False
    nan_ok: bool = False
    digits: str = ".4g"
    short: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME.match(self.name):
            raise ParameterError(f"column name {self.name!r} is not an identifier-like string (letters, digits, _)")
        if not isinstance(self.label, str) or not self.label:
            raise ParameterError(f"column {self.name!r}: label must be a non-empty string")
        if self.better not in BETTER:
            raise ParameterError(f"column {self.name!r}: better must be one of {', '.join(BETTER)}, not {self.better!r}")
        if self.scope not in SCOPES:
            raise ParameterError(f"column {self.name!r}: scope must be one of {', '.join(SCOPES)}, not {self.scope!r}")
        if not isinstance(self.short, str) or len(self.short) > SHORT_LABEL:
            raise ParameterError(f"column {self.name!r}: short label {self.short!r} is longer than {SHORT_LABEL} "
                                 "characters")
        try:
            format(1.5, self.digits)
        except (ValueError, TypeError):
            raise ParameterError(f"column {self.name!r}: digits {self.digits!r} is not a format spec") from None

    @property
    def heading(self) -> str:
        """``label [unit]`` for tables and axes."""
        return f"{self.label} [{self.unit}]" if self.unit else self.label

    @property
    def short_label(self) -> str:
        """The short label, else the label."""
        return self.short or self.label

    def text(self, value: Any) -> str:
        """``value`` formatted for display; ``–`` for missing or NaN."""
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return "–"
        if isinstance(value, (int, float)):
            return format(value, self.digits)
        return str(value)

    def is_better(self, a: float, b: float) -> bool:
        """True when ``a`` is strictly better than ``b`` (never for ``better = "none"``)."""
        if self.better == "higher":
            return a > b
        if self.better == "lower":
            return a < b
        return False

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def as_columns(declared: Any) -> tuple[Column, ...]:
    """``declared`` checked to be a sequence of :class:`Column` with unique names; ParameterError otherwise."""
    if isinstance(declared, Column) or not isinstance(declared, Iterable) or isinstance(declared, (str, bytes)):
        raise ParameterError(f"columns must be a sequence of bench.core.columns.Column, not {type(declared).__name__}")
    columns = tuple(declared)
    for column in columns:
        if not isinstance(column, Column):
            raise ParameterError(f"columns must be bench.core.columns.Column values, found {type(column).__name__}")
    names = [c.name for c in columns]
    duplicated = sorted({n for n in names if names.count(n) > 1})
    if duplicated:
        raise ParameterError(f"columns declared twice: {', '.join(duplicated)}")
    return columns


def from_dicts(rows: Iterable[Mapping[str, Any]]) -> tuple[Column, ...]:
    """Columns from their stored dictionaries (unknown keys ignored), first declaration of a name wins."""
    known = set(Column.__dataclass_fields__)
    seen: dict[str, Column] = {}
    for row in rows:
        column = Column(**{k: v for k, v in row.items() if k in known})
        seen.setdefault(column.name, column)
    return tuple(seen.values())


# The engine's own job-level columns (ResourceMeter), declared like a metric's.
ENGINE_COLUMNS = (
    Column("wall_s", "wall time", "s", "lower", "job", headline=True, digits=".3g", short="wall"),
    Column("cpu_s", "CPU time", "s", "lower", "job", digits=".3g"),
    Column("peak_mem_mb", "peak memory", "MB", "lower", "job", headline=True, digits=".0f", short="memory"),
    Column("peak_gpu_mem_mb", "peak GPU memory", "MB", "lower", "job", nan_ok=True, digits=".0f"),
    Column("scoring_s", "engine scoring time (not charged)", "s", "none", "job", digits=".3g"),
    Column("iterations", "iterations", "", "none", "job", digits=".0f"),
    Column("iterate_block", "voxels per block side on which the iterates were scored (bench.scoring.iterate_grid)",
           "", "none", "job", digits=".0f"),
)
