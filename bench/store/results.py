"""The results store of one run: ``results/<run-id>/``.

Layout::

    run.json                    schema version and the run's inputs
    parts/<job-key>.parquet     the rows of one finished (method, dataset) job
    artifacts/<job-key>/        volumes.npz (≤ 64³ float16 recon and truth), displacement.npz (a joint
                                method's displacement field, ≤ 64³ float16 µm), columns.json
                                (declared columns), info.json (the method's own diagnostics:
                                chosen iteration, weight, …), history.parquet (scored iterates),
                                profiles.parquet, velocity.parquet, error.txt
    results.parquet             every part concatenated: one row per
                                (method, params, dataset, instant)

Every file is written to a temporary name in its folder and moved into place
with :func:`os.replace`, so a reader sees a whole file or none, and a run
killed at any moment leaves only complete parts. A job's part is written
after its artifacts: a part file means the job is done. A run folder (its
``run.json``) is created by its first write: with its first finished job.

The job cache ``<results-root>/jobs/`` has the same ``parts/`` and
``artifacts/`` layout, by job key, without ``run.json`` (so it is no run):
a job is computed once into it, under the lock ``jobs/locks/<job-key>.lock``,
and :meth:`ResultStore.link_job` copies it into every run folder that
includes it (artifacts as hard links where the file system allows), adding
that run's own columns (``run_id``, ``profile``, a sweep's study labels).
"""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from contextlib import AbstractContextManager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
from skimage.transform import resize

from bench.core.columns import Column, from_dicts
from bench.core.errors import BenchError
from bench.core.files import atomic_write, exclusive
from bench.core.problem import EvalGrid

SCHEMA_VERSION = 2  # 2: engine-scored histories, declared columns (columns.json)
MANIFEST = "run.json"
RESULTS_FILE = "results.parquet"
COLUMNS_FILE = "columns.json"
VOLUMES_FILE = "volumes.npz"
DISPLACEMENT_FILE = "displacement.npz"
INFO_FILE = "info.json"
ERROR_FILE = "error.txt"
JOBS_FOLDER = "jobs"  # the job cache under a results root
ARTIFACT_SIZE = 64  # voxels: artifact volumes are at most 64³
REQUIRED_ARTIFACTS = (VOLUMES_FILE, COLUMNS_FILE)  # what every ok job's artifact folder holds


def downsample(volume: np.ndarray, size: int = ARTIFACT_SIZE) -> np.ndarray:
    """``volume`` resized (anti-aliased, trilinear) so no axis exceeds ``size`` voxels.

    The box is kept: voxel i of the result covers the same µm as on an
    :class:`EvalGrid` of the new shape over the same bounds.
    """
    shape = tuple(min(n, size) for n in volume.shape)
    if shape == volume.shape:
        return np.asarray(volume, dtype=np.float32)
    small = resize(volume.astype(np.float32), shape, order=1, anti_aliasing=True, preserve_range=True)
    return small.astype(np.float32)


def _json_value(value: Any) -> Any:
    """A value ``json.dumps`` cannot write, as one it can: numpy arrays and scalars as lists and numbers."""
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    return str(value)


def _half_precision(volumes: np.ndarray) -> tuple[np.ndarray, float]:
    """float16 volumes scaled to peak magnitude 1, and the scale that restores them."""
    scale = float(np.max(np.abs(volumes))) if volumes.size else 0.0
    scale = scale if scale > 0 else 1.0
    return (volumes / scale).astype(np.float16), scale


def _small_displacement(field: np.ndarray) -> np.ndarray:
    """A displacement field (pairs, nz, ny, nx, 3) µm on at most 64³ voxels (each component :func:`downsample`d;
    the box is kept), float16: 3 significant digits, below 0.05 µm at the flows' ≤ 100 µm displacements."""
    small = np.stack([np.stack([downsample(pair[..., c]) for c in range(3)], axis=-1) for pair in field])
    return small.astype(np.float16)


def _save_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    with open(path, "wb") as file:  # a file object: numpy would append ".npz" to a temporary name
        np.savez_compressed(file, **arrays)


def _link_or_copy(source: str, target: str) -> None:
    """Hard-link ``source`` to ``target``, or copy it where links are impossible (another file system)."""
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


class ResultStore:
    """Reads and writes one run folder (open it with :meth:`open`) or the job cache (:func:`job_cache`)."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self.parts_dir = self.run_dir / "parts"
        self.artifacts_root = self.run_dir / "artifacts"
        self._manifest: str | None = None  # run.json to write before the first file, for an opened run

    @classmethod
    def open(cls, run_dir: Path, *, inputs: Mapping[str, Any] | None = None,
             view_numbers: Sequence[int] | None = None) -> "ResultStore":
        """A run folder written with this schema version; it is created (with ``run.json``) by the first write.

        ``run.json`` holds the run's ``inputs`` (which name it) and the
        ``view_numbers`` of its calibration (what a job's ``views = all`` means).

        Raises :class:`BenchError` when the folder was written by another
        schema version or is not a run folder at all.
        """
        store = cls(run_dir)
        manifest = store.run_dir / MANIFEST
        if manifest.exists():
            store.check_manifest(manifest)
            return store
        if has_jobs(store.run_dir):
            raise BenchError(f"{store.run_dir} holds results but no {MANIFEST}: use another --out folder")
        store._manifest = json.dumps(
            {"schema_version": SCHEMA_VERSION, "created": now_iso(), "inputs": dict(inputs or {}),
             **({"view_numbers": list(view_numbers)} if view_numbers is not None else {})}, indent=2
        )
        return store

    def _create(self) -> None:
        """Write ``run.json`` of an opened run that has none yet (every write calls this first)."""
        if self._manifest is not None:
            text, self._manifest = self._manifest, None
            atomic_write(self.run_dir / MANIFEST, lambda p: p.write_text(text))

    def check_manifest(self, manifest: Path) -> None:
        try:
            version = json.loads(manifest.read_text()).get("schema_version")
        except (OSError, ValueError, AttributeError) as exc:
            raise BenchError(f"cannot read {manifest} ({exc}): use another --out folder") from None
        if version != SCHEMA_VERSION:
            raise BenchError(
                f"{self.run_dir} was written with results schema version {version}, this version writes "
                f"{SCHEMA_VERSION}: use another --out folder (or move the old one away)"
            )

    # ----------------------------------------------------------------- jobs
    def part_path(self, job_key: str) -> Path:
        return self.parts_dir / f"{job_key}.parquet"

    def artifact_dir(self, job_key: str) -> Path:
        return self.artifacts_root / job_key

    def job_status(self, job_key: str) -> str | None:
        """``"ok"`` when the job is stored with every row ok and its artifacts whole, ``"failed"`` when stored
        otherwise, else None (not stored, or ok with an artifact missing: to be linked or computed again)."""
        path = self.part_path(job_key)
        if not path.exists():
            return None
        status = read_table(path, "job part", f"delete it (rm {path}) and run the same command again")["status"]
        if not (len(status) and (status == "ok").all()):
            return "failed"
        return None if self.missing_artifacts(job_key) else "ok"

    def missing_artifacts(self, job_key: str) -> list[str]:
        """What an ok job's artifact folder lacks: each of :data:`REQUIRED_ARTIFACTS` it does not hold, as its
        name, and each artifact it holds that cannot be read back (truncated, overwritten), as ``name (damaged)``."""
        folder = self.artifact_dir(job_key)
        missing = [name for name in REQUIRED_ARTIFACTS if not (folder / name).is_file()]
        held = sorted(folder.iterdir()) if folder.is_dir() else []
        return missing + [f"{path.name} (damaged)" for path in held if path.is_file() and not readable(path)]

    def write_artifacts(
        self,
        job_key: str,
        *,
        volumes: np.ndarray | None,
        truth: np.ndarray | None,
        grid: EvalGrid,
        times_s: np.ndarray,
        tables: Mapping[str, pd.DataFrame | None] | None = None,
        columns: Sequence[Mapping[str, Any]] = (),
        error: str | None = None,
        displacement_um: np.ndarray | None = None,
        info: Mapping[str, Any] | None = None,
    ) -> Path:
        """Write a job's small artifacts; call before :meth:`write_job`.

        ``volumes.npz`` holds ``recon`` and ``truth`` as float16 arrays
        (instants, ≤64, ≤64, ≤64) scaled to peak 1, with ``recon_scale`` and
        ``truth_scale`` restoring the intensities, ``bounds_um`` (the eval
        grid's box, so the small grid is ``EvalGrid(shape, bounds_um)``) and
        ``times_s``. Each of ``tables`` (``history``, ``profiles``,
        ``velocity``) is written as ``<name>.parquet``; ``columns`` (the declared
        result columns, :mod:`bench.core.columns`) as ``columns.json``. A
        joint method's ``displacement_um`` (pairs, nz, ny, nx, 3) µm goes to
        ``displacement.npz``: ``displacement_um`` float16 on its own grid (at
        most 64³, :func:`_small_displacement`), ``bounds_um`` and ``times_s``.
        The method's ``info`` goes to ``info.json`` (numpy values as lists and
        numbers, anything else JSON cannot hold as its ``str``).
        """
        self._create()
        folder = self.artifact_dir(job_key)
        folder.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, np.ndarray] = {
            "bounds_um": np.asarray(grid.bounds_um, dtype=np.float64),
            "times_s": np.asarray(times_s, dtype=np.float64),
        }
        for name, stack in (("recon", volumes), ("truth", truth)):
            if stack is not None:
                small, scale = _half_precision(np.stack([downsample(v) for v in stack]))
                arrays[name], arrays[f"{name}_scale"] = small, np.float64(scale)
        atomic_write(folder / VOLUMES_FILE, lambda p: _save_npz(p, arrays))
        if displacement_um is not None:
            motion = {"displacement_um": _small_displacement(displacement_um), "bounds_um": arrays["bounds_um"],
                      "times_s": arrays["times_s"]}
            atomic_write(folder / DISPLACEMENT_FILE, lambda p: _save_npz(p, motion))
        for name, table in (tables or {}).items():
            if table is not None and len(table):
                atomic_write(folder / f"{name}.parquet", lambda p, t=table: t.to_parquet(p, index=False))
        if columns:
            text = json.dumps(list(columns), indent=1, ensure_ascii=False)
            atomic_write(folder / COLUMNS_FILE, lambda p: p.write_text(text, encoding="utf-8"))
        if info:
            text = json.dumps(dict(info), indent=1, ensure_ascii=False, default=_json_value)
            atomic_write(folder / INFO_FILE, lambda p: p.write_text(text, encoding="utf-8"))
        if error:
            atomic_write(folder / ERROR_FILE, lambda p: p.write_text(error))
        return folder

    def write_part(self, job_key: str, rows: list[Mapping[str, Any]] | pd.DataFrame) -> Path:
        """Store a finished job's rows atomically (call after :meth:`write_artifacts`)."""
        self._create()
        table = pd.DataFrame(rows if isinstance(rows, pd.DataFrame) else [dict(row) for row in rows])
        table["schema_version"] = SCHEMA_VERSION
        path = self.part_path(job_key)
        atomic_write(path, lambda p: table.to_parquet(p, index=False))
        return path

    def write_job(self, job_key: str, rows: list[Mapping[str, Any]]) -> Path:
        """:meth:`write_part`, then rebuild ``results.parquet``."""
        self.write_part(job_key, rows)
        return self.rebuild()

    def lock(self, job_key: str, *, wait: bool = True) -> AbstractContextManager[bool]:
        """The exclusive lock of one job (:func:`bench.core.files.exclusive`): one process computes it."""
        return exclusive(self.run_dir / "locks" / f"{job_key}.lock", wait=wait)

    def link_job(self, source: "ResultStore", job_key: str, run_columns: Mapping[str, Any]) -> None:
        """Copy a job stored in ``source`` (the job cache) into this store, with this run's ``run_columns``.

        Artifacts are hard-linked (copied across file systems; the cache
        replaces files, never rewrites them), then the part is written with
        ``run_columns`` first and in place of the source's values.
        """
        self._create()
        target = self.artifact_dir(job_key)
        shutil.rmtree(target, ignore_errors=True)  # an earlier failed attempt's files (error.txt)
        shutil.copytree(source.artifact_dir(job_key), target, copy_function=_link_or_copy)
        path = source.part_path(job_key)
        rows = read_table(path, "job part", f"delete it (rm {path}) and run the same command again")
        run = pd.DataFrame([dict(run_columns)] * len(rows))
        self.write_part(job_key, pd.concat([run, rows.drop(columns=list(run_columns), errors="ignore")], axis=1))

    def write_run_table(self, name: str, table: pd.DataFrame) -> Path:
        """Write a run-level CSV table ``name`` (the agreement between methods) atomically; its path."""
        self._create()
        path = self.run_dir / name
        atomic_write(path, lambda p: table.to_csv(p, index=False))
        return path

    # ----------------------------------------------------------------- tables
    def read_parts(self) -> pd.DataFrame:
        """Every stored row, concatenated from the part files."""
        parts = sorted(self.parts_dir.glob("*.parquet")) if self.parts_dir.exists() else []
        tables = [read_table(path, "job part", f"delete it (rm {path}) and run the same command again")
                  for path in parts]
        return pd.concat(tables, ignore_index=True) if tables else pd.DataFrame()

    def rebuild(self) -> Path:
        """Rewrite ``results.parquet`` as the concatenation of the parts."""
        self._create()
        path = self.run_dir / RESULTS_FILE
        table = self.read_parts()
        atomic_write(path, lambda p: table.to_parquet(p, index=False))
        return path

    def read_columns(self) -> tuple[Column, ...]:
        """The declared columns of every stored job (``artifacts/*/columns.json``), each name once."""
        files = sorted(self.artifacts_root.glob(f"*/{COLUMNS_FILE}")) if self.artifacts_root.exists() else []
        return from_dicts(row for path in files if readable(path)  # a damaged one is reported, not read
                          for row in json.loads(path.read_text(encoding="utf-8")))

    def read(self) -> pd.DataFrame:
        """The run's result table (``results.parquet``; the parts if it is not yet written)."""
        path = self.run_dir / RESULTS_FILE
        if not path.exists():
            return self.read_parts()
        return read_table(path, "results file", f"delete it (rm {path}): it is rebuilt from the run's parts")


def read_table(path: Path, what: str, repair: str) -> pd.DataFrame:
    """The parquet table at ``path``; a :class:`BenchError` naming it and ``repair`` when it cannot be read."""
    try:
        return pd.read_parquet(path)
    except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid is a ValueError
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise BenchError(f"{what} {path} is damaged ({reason}); {repair}") from None


def readable(path: Path) -> bool:
    """Whether an artifact file reads back whole enough to use: a ``.npz`` archive's directory, a ``.parquet``
    table's footer, a ``.json`` document (a truncated or overwritten file fails; other files pass)."""
    try:
        if path.suffix == ".npz":
            with zipfile.ZipFile(path) as archive:
                archive.namelist()
        elif path.suffix == ".parquet":
            pq.read_metadata(path)
        elif path.suffix == ".json":
            json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):  # ArrowInvalid and JSONDecodeError: ValueError
        return False
    return True


def job_cache(results_root: str | Path) -> ResultStore:
    """The job cache of a results root: ``<results_root>/jobs/`` (module docstring)."""
    return ResultStore(Path(results_root) / JOBS_FOLDER)


def has_jobs(run_dir: str | Path) -> bool:
    """Whether the run folder holds at least one stored job (``parts/*.parquet``)."""
    parts = Path(run_dir) / "parts"
    return parts.is_dir() and any(parts.glob("*.parquet"))
