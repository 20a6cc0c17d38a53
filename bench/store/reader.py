"""The results store's read API: a stored run and its stored jobs, found and read without building paths.

The layout is :mod:`bench.store.results`'; the report, the agreement between
methods and :func:`read_results` read through :class:`StoredRun` and
:class:`StoredJob`, so no other module knows where a file lies.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd

from bench.core.columns import Column
from bench.core.errors import BenchError
from bench.core.problem import EvalGrid
from bench.store.results import (DISPLACEMENT_FILE, ERROR_FILE, INFO_FILE, MANIFEST, RESULTS_FILE, VOLUMES_FILE,
                                 ResultStore, has_jobs)


@dataclass(frozen=True)
class StoredJob:
    """One stored job's artifacts: volumes (≤ 64³), tables, the declared columns and the error trace."""

    key: str
    folder: Path

    @cached_property
    def volumes(self) -> dict[str, np.ndarray] | None:
        """``recon``, ``truth`` (float16, instants × z × y × x), ``bounds_um`` and the times; None if absent."""
        path = self.folder / VOLUMES_FILE
        if not path.exists():
            return None
        try:
            with np.load(path) as saved:
                return {name: saved[name] for name in saved.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile):  # damaged: reported by missing_artifacts
            return None

    @property
    def grid(self) -> EvalGrid | None:
        """The grid of the stored volumes (coarser than the eval grid above 64³)."""
        v = self.volumes
        if v is None or ("recon" not in v and "truth" not in v):
            return None
        shape = (v["recon"] if "recon" in v else v["truth"]).shape[1:]
        return EvalGrid(tuple(shape), tuple(tuple(b) for b in v["bounds_um"]))

    def volume(self, name: str, instant: int) -> np.ndarray | None:
        """``recon`` or ``truth`` at ``instant`` as float32, None if not stored."""
        v = self.volumes
        if v is None or name not in v or instant >= len(v[name]):
            return None
        return v[name][instant].astype(np.float32)

    def intensities(self, name: str) -> np.ndarray | None:
        """Every instant of ``recon`` or ``truth`` as float32 in its own intensities (the stored peak-1 volumes
        times their saved scale), None if not stored."""
        v = self.volumes
        if v is None or name not in v:
            return None
        return v[name].astype(np.float32) * float(v[f"{name}_scale"])

    @cached_property
    def displacement(self) -> tuple[np.ndarray, EvalGrid] | None:
        """A joint method's displacement field (pairs, nz, ny, nx, 3) µm as float32 and its grid (over the eval
        grid's box); None when the method reported none or the file is damaged."""
        path = self.folder / DISPLACEMENT_FILE
        if not path.exists():
            return None
        try:
            with np.load(path) as saved:
                field, bounds = saved["displacement_um"].astype(np.float32), saved["bounds_um"]
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):  # damaged: missing_artifacts names it
            return None
        return field, EvalGrid(tuple(int(n) for n in field.shape[1:4]), tuple(tuple(b) for b in bounds))

    def table(self, name: str) -> pd.DataFrame | None:
        """Artifact table ``name`` (history, profiles, velocity, recovered_velocity), None when absent or
        damaged (:meth:`StoredRun.missing_artifacts` names it)."""
        path = self.folder / f"{name}.parquet"
        if not path.exists():
            return None
        try:
            return pd.read_parquet(path)
        except (OSError, ValueError):  # pyarrow's ArrowInvalid is a ValueError
            return None

    @cached_property
    def info(self) -> dict[str, Any]:
        """The method's own diagnostics (``info.json``: chosen iteration, weight, …); {} when it wrote none or
        the file is damaged."""
        path = self.folder / INFO_FILE
        try:
            return json.loads(path.read_text(encoding="utf-8")) if path.exists() else {}
        except (OSError, ValueError):
            return {}

    @property
    def trace(self) -> str:
        """The traceback of a failed job ("" when it succeeded)."""
        path = self.folder / ERROR_FILE
        return path.read_text(errors="replace") if path.exists() else ""


@dataclass(frozen=True)
class StoredRun:
    """One run folder: its manifest, result rows, declared columns and jobs (open it with :meth:`open`)."""

    folder: Path

    @classmethod
    def open(cls, run_dir: str | Path) -> "StoredRun":
        """The run at ``run_dir``, after checking its manifest's schema version (:class:`BenchError` if none)."""
        run = cls(Path(run_dir))
        manifest = run.folder / MANIFEST
        if not manifest.exists():
            raise BenchError(f"{run.folder} is not a results folder (no {MANIFEST}); run 'python -m bench run' first")
        ResultStore(run.folder).check_manifest(manifest)
        return run

    @cached_property
    def manifest(self) -> dict[str, Any]:
        return json.loads((self.folder / MANIFEST).read_text())

    @property
    def view_numbers(self) -> list[int] | None:
        """The views of the run's calibration (every view a job's ``views = all`` means), None for runs stored
        before the manifest recorded them."""
        views = self.manifest.get("view_numbers")
        return [int(v) for v in views] if views is not None else None

    def rows(self) -> pd.DataFrame:
        """The run's result table."""
        return ResultStore(self.folder).read()

    def columns(self) -> tuple[Column, ...]:
        """The declared columns of every stored job."""
        return ResultStore(self.folder).read_columns()

    def missing_artifacts(self) -> list[str]:
        """One line per successful job whose artifacts are incomplete: the job and the files it lacks or holds
        damaged (:meth:`bench.store.results.ResultStore.missing_artifacts`)."""
        table, store = self.rows(), ResultStore(self.folder)
        if not len(table):
            return []
        lines = []
        for key, rows in table.groupby("job_key", sort=True):
            missing = store.missing_artifacts(str(key)) if (rows["status"] == "ok").all() else []
            if missing:
                row = rows.iloc[0]
                what = ", ".join(name.replace(" (damaged)", " damaged") if name.endswith(" (damaged)")
                                 else f"{name} missing" for name in missing)
                lines.append(f"{row['method']} on {row['dataset']} (job {key}): {what} in "
                             f"{store.artifact_dir(str(key))}")
        return lines

    def job(self, key: str) -> StoredJob:
        return StoredJob(str(key), ResultStore(self.folder).artifact_dir(str(key)))

    def run_table(self, name: str, columns: Sequence[str]) -> tuple[pd.DataFrame | None, str]:
        """The run-level CSV table ``name`` (the agreement files) and "" when it holds ``columns``; (None, "")
        when the run has none, (None, why) when it cannot be read or lacks a column."""
        path = self.folder / name
        if not path.exists():
            return None, ""
        try:
            frame = pd.read_csv(path)
        except (OSError, ValueError) as error:
            return None, f"{path.name} cannot be read ({error}): it is left out."
        missing = [c for c in columns if c not in frame]
        if missing:
            return None, f"{path.name} has no column {', '.join(missing)}: it is left out."
        return frame, ""

    @property
    def modified(self) -> float:
        """Latest modification time of the folder, its manifest and its result table."""
        paths = [self.folder, self.folder / MANIFEST, self.folder / RESULTS_FILE]
        return max(p.stat().st_mtime for p in paths if p.exists())


def read_results(run_dir: str | Path) -> pd.DataFrame:
    """The result table of a run folder, after checking its schema version."""
    return StoredRun.open(run_dir).rows()


def list_runs(results_root: str | Path) -> list[Path]:
    """Run folders (with a manifest and at least one stored job) under ``results_root``, oldest first."""
    root = Path(results_root)
    runs = [p for p in root.iterdir() if (p / MANIFEST).is_file() and has_jobs(p)] if root.is_dir() else []
    return sorted(runs, key=lambda p: StoredRun(p).modified)


def find_run(run: str, results_root: str | Path) -> Path:
    """The folder of run ``run``: a run id under ``results_root``, ``latest``, or a run folder's path.

    Raises :class:`BenchError` listing the runs that exist when there is no such run.
    """
    runs = list_runs(results_root)
    if run == "latest":
        if not runs:
            raise BenchError(f"no runs in {results_root}: run 'python -m bench run' first or give --results DIR")
        return runs[-1]
    for candidate in (Path(results_root) / run, Path(run)):
        if (candidate / MANIFEST).is_file():
            return candidate
    names = ", ".join(p.name for p in reversed(runs)) or "none"
    raise BenchError(f"no run {run!r} in {results_root}; runs there (newest first): {names}; or use 'latest'")
