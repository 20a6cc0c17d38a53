"""The one progress-display policy: live tqdm bars on a terminal, plain lines or nothing in a log.

When stderr is a terminal, :func:`progress_bar` returns a tqdm bar. When it
is not (a file, a pipe, a CI log), a bar never writes carriage returns or
cursor escapes: a ``per_line`` bar (the jobs of a run or sweep) prints one
line per step, ``desc: n/total unit``; any other bar is quiet.
"""

from __future__ import annotations

import sys
from typing import Any, TextIO

from tqdm.auto import tqdm


class LineProgress:
    """A progress display for a log: one line ``desc: n/total unit`` on stderr per :meth:`update`."""

    def __init__(self, *, total: int | None = None, initial: int = 0, desc: str = "", unit: str = "it",
                 file: TextIO | None = None) -> None:
        self.total, self.n, self.desc, self.unit = total, initial, desc, unit
        self._file = file

    def update(self, n: int = 1) -> None:
        self.n += n
        total = "" if self.total is None else f"/{self.total}"
        print(f"{self.desc}: {self.n}{total} {self.unit}", file=self._file or sys.stderr, flush=True)

    def refresh(self) -> None:
        """Nothing to redraw: lines are printed by :meth:`update`."""

    def close(self) -> None:
        """Nothing to clear."""

    def __enter__(self) -> "LineProgress":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def on_terminal() -> bool:
    """True when stderr is an interactive terminal (bars may redraw in place)."""
    isatty = getattr(sys.stderr, "isatty", None)
    return bool(isatty and isatty())


def progress_bar(*, enabled: bool = True, per_line: bool = False, total: int | None = None, initial: int = 0,
                 desc: str = "", unit: str = "it", leave: bool = True, **options: Any) -> Any:
    """A tqdm bar on a terminal; off one, a :class:`LineProgress` when ``per_line`` else a disabled bar.

    ``enabled`` False is always a disabled bar; ``options`` go to tqdm (``dynamic_ncols`` …).
    """
    if enabled and not on_terminal():
        if per_line:
            return LineProgress(total=total, initial=initial, desc=desc, unit=unit)
        enabled = False
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, leave=leave, disable=not enabled, **options)


def note(text: str) -> None:
    """``text`` as one line on stderr, above any live bar."""
    tqdm.write(text, file=sys.stderr)
