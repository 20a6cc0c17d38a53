"""A store entry's life: built in a hidden folder, published whole, sealed with content hashes, verified on load.

An entry (a synthetic dataset or an imported recording) is a folder under the
data root holding ``meta.json`` and the files it lists. It is built in a
temporary folder ``.<entry>.build-<pid>@<host>.<random>.tmp`` inside the
root and renamed into place when complete, so it is either whole or absent;
:func:`seal` records the size and blake2b hash of every file and of
``meta.json`` itself, and :func:`check_entry` says why an entry can no longer
be trusted.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shlex
import shutil
import socket
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np
import tifffile

from bench.core.errors import BenchError, DatasetError
from bench.core.files import file_hash
from bench.core.params import params_dict
from bench.core.plugins import PROFILES
from bench.core.progress import note

# Bump when rendering, flows, ground truth or the file layout change: old entries are rebuilt.
SYNTHESIS_VERSION = 2


STALE_BUILD_S = 3600.0  # a temporary build folder of another host left this long without a write is abandoned


_BUILD_NAME = re.compile(r"^\.(?P<entry>.+?)\.build-(?P<pid>\d+)@(?P<host>.+)\.[^.]+\.tmp$")


def dataset_registry():
    from bench.core.registry import default_registry

    return default_registry()


def code_version() -> str:
    """The git commit of the checkout (``-dirty`` when tracked files differ), else the package version."""
    from bench.core.resources import git_commit

    commit = git_commit()
    if commit != "unknown":
        return commit
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"fimic-bench {version('fimic-bench')}"
    except PackageNotFoundError:
        return "unknown"


def is_complete(path: Path) -> bool:
    """Whether ``path`` is a whole entry: meta.json and every file it lists."""
    try:
        meta = json.loads((Path(path) / "meta.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return all((Path(path) / f).is_file() for f in meta.get("files", ()))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def announce(text: str) -> None:
    note(text)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _newest_mtime(folder: Path) -> float:
    return max([folder.stat().st_mtime, *(p.stat().st_mtime for p in folder.rglob("*"))])


def _stale_reason(folder: Path, now: float) -> str | None:
    """Why the temporary build folder ``folder`` is abandoned, or None while its build may still run.

    One of this host whose process is gone is stale at once; one of another
    host, or named by an older version (no process id), after
    :data:`STALE_BUILD_S` without a write.
    """
    match = _BUILD_NAME.match(folder.name)
    if match and match["host"] == socket.gethostname():
        pid = int(match["pid"])
        return None if _process_alive(pid) else f"its build process {pid} is gone"
    idle_s = now - _newest_mtime(folder)
    return f"nothing was written in it for {idle_s / 3600:.1f} h" if idle_s > STALE_BUILD_S else None


def remove_stale_builds(root: Path) -> list[Path]:
    """Remove the temporary folders of interrupted builds in ``root`` (see :func:`_stale_reason`), saying why."""
    removed = []
    now = time.time()
    for folder in sorted(Path(root).glob(".*.tmp")):
        try:
            reason = _stale_reason(folder, now) if folder.is_dir() else None
        except FileNotFoundError:  # removed by its own build meanwhile
            continue
        if reason:
            shutil.rmtree(folder, ignore_errors=True)
            announce(f"removed {folder}: left by an interrupted build ({reason})")
            removed.append(folder)
    return removed


def _work_folder(root: Path, final: Path) -> Path:
    """A new private temporary folder in ``root`` named after ``final``, this host and this process."""
    prefix = f".{final.name}.build-{os.getpid()}@{socket.gethostname()}."
    try:
        return Path(tempfile.mkdtemp(prefix=prefix, suffix=".tmp", dir=root))
    except OSError as exc:
        raise DatasetError(f"dataset folder {root} is not writable ({exc.strerror}); choose another with --out DIR") \
            from None


@contextmanager
def build_folder(root: Path, final: Path) -> Iterator[Path]:
    """A temporary folder in ``root`` to build entry ``final`` in (:func:`_work_folder`, so
    :func:`remove_stale_builds` finds it after a kill), removed on any error or interrupt."""
    work = _work_folder(root, final)
    try:
        yield work
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise


def publish(work: Path, final: Path, *, replace: bool) -> None:
    """Rename the complete build folder ``work`` to ``final``. Where ``final`` exists, ``replace`` moves it aside
    and removes it; otherwise ``work`` is dropped (another process published the same entry meanwhile)."""
    work.chmod(0o777 & ~_umask())  # mkdtemp makes it private
    if not final.exists():
        os.replace(work, final)
    elif replace:
        old = _work_folder(final.parent, final)
        os.replace(final, old / final.name)
        os.replace(work, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        shutil.rmtree(work, ignore_errors=True)


def _meta_hash(meta: Mapping[str, Any]) -> str:
    """Hash of meta.json's content but its own hash: any edit of the file shows."""
    text = json.dumps({k: v for k, v in meta.items() if k != "meta_hash"}, sort_keys=True, ensure_ascii=False)
    return hashlib.blake2b(text.encode(), digest_size=32).hexdigest()


def seal(entry: Path, calibration: Path | None, calibration_hash: str) -> None:
    """Record the calibration file and the size and blake2b hash of every file in the entry's meta.json."""
    meta = read_meta(entry)
    meta["calibration_file"] = str(Path(calibration).resolve()) if calibration is not None else ""
    meta["calibration_hash"] = calibration_hash
    meta["checksums"] = {name: {"size": (entry / name).stat().st_size, "blake2b": file_hash(entry / name)}
                         for name in meta["files"]}
    meta["meta_hash"] = _meta_hash(meta)
    text = json.dumps(meta, indent=2, ensure_ascii=False) + "\n"
    (entry / "meta.json").write_text(text, encoding="utf-8")


_VERIFIED: set[tuple[str, int, int]] = set()  # (file, size, mtime_ns) whose content hash matched, this process


def _verified(file: Path) -> tuple[str, int, int]:
    stat = file.stat()
    return str(file.resolve()), stat.st_size, stat.st_mtime_ns


def _check_headers(path: Path, meta: Mapping[str, Any]) -> str | None:
    """Every image's shape and dtype from its TIFF header against meta.json (what the hashes cannot name)."""
    n = int(meta["ei_size_px"])
    expected = {"sensor": tuple(meta["sensor_shape"]), "views": (len(meta["views"]), n, n)}
    for i in range(len(meta["times_s"])):
        for kind, shape in expected.items():
            file = path / f"{kind}_t{i}.tif"
            if file.name not in meta["files"]:
                continue
            try:
                with tifffile.TiffFile(file) as tif:
                    found = (tuple(tif.series[0].shape), np.dtype(tif.series[0].dtype))
            except (OSError, ValueError, IndexError, tifffile.TiffFileError) as exc:
                return f"{file} is not a readable TIFF ({exc})"
            if found != (shape, np.dtype(np.uint16)):
                return f"{file}: found shape {found[0]} {found[1]}, expected {shape} uint16"
    return None


@dataclass(frozen=True)
class EntryProblem:
    """Why an entry cannot be trusted; ``unverifiable`` when it only lacks content hashes (an older build)."""

    text: str
    unverifiable: bool = False

    def __str__(self) -> str:
        return self.text


def check_entry(path: Path) -> EntryProblem | None:
    """Why the entry at ``path`` cannot be trusted (a file changed, damaged or missing, or no hashes), or None.

    Image headers are checked, then the size and blake2b hash of every file
    listed in meta.json and meta.json's own hash. A file whose (size,
    mtime) already matched in this process is not read again.
    """
    path = Path(path)
    try:
        meta = read_meta(path)
    except DatasetError as exc:
        return EntryProblem(str(exc))
    try:
        problem = _check_headers(path, meta)
    except (KeyError, TypeError, ValueError) as exc:
        return EntryProblem(f"{path / 'meta.json'} lacks or garbles {exc} (not written by this version)")
    if problem:
        return EntryProblem(problem)
    checksums = meta.get("checksums")
    if not checksums:
        return EntryProblem(f"{path} has no content hashes (built before they were recorded), so it cannot be "
                            "verified", unverifiable=True)
    if meta.get("meta_hash") != _meta_hash(meta):
        return EntryProblem(f"{path / 'meta.json'} was edited after the build (its content hash differs)")
    for name in meta["files"]:
        file, recorded = path / name, checksums.get(name)
        if recorded is None:
            return EntryProblem(f"{file} has no recorded content hash")
        try:
            seen = _verified(file)
        except FileNotFoundError:
            return EntryProblem(f"{file} is missing")
        if seen in _VERIFIED:
            continue
        if seen[1] != recorded["size"]:
            return EntryProblem(f"{file} has {seen[1]} bytes, {recorded['size']} when built (truncated or replaced)")
        if file_hash(file) != recorded["blake2b"]:
            return EntryProblem(f"{file} differs from its content when built (same size, other bytes: changed or "
                                "damaged)")
        _VERIFIED.add(seen)
    return None


def import_command(path: Path, meta: dict[str, Any]) -> str:
    """The ``datasets import`` command that imports the recording at ``path`` again (from its meta.json)."""
    path, times = Path(path), [float(t) for t in meta.get("times_s") or []]
    sources = meta.get("sources") or []
    name = str(meta.get("dataset", "NAME"))
    if len(sources) < 1 + len(times) or not times:
        return (f"python -m bench datasets import {shlex.quote(name)} --images FRAMES --calibration CSV "
                f"--out {shlex.quote(str(path.parent))}")
    calibration, images, reference = sources[0], sources[1:1 + len(times)], sources[1 + len(times):]
    words = ["python", "-m", "bench", "datasets", "import", name, "--images", *images, "--calibration", calibration,
             *(["--reference", reference[0]] if reference else []),
             "--times", ",".join(repr(t) for t in times), "--contrast", str(meta.get("contrast", "bright")),
             "--dark-offset", repr(float(meta.get("camera", {}).get("dark_offset_counts", 0.0))),
             "--background", str(meta.get("preprocess", {}).get("background", "fit")),
             "--optics", "none" if meta.get("psf", {}).get("model") == "none" else "fimic",
             "--grid", str((meta.get("eval_grid", {}).get("shape") or [256])[0]), "--out", str(path.parent)]
    return " ".join(shlex.quote(w) for w in words)


def rebuild_command(path: Path) -> str:
    """The ``datasets build`` command that rebuilds the entry at ``path`` (from its meta.json); for an imported
    recording, the ``datasets import`` command that imports it again."""
    path = Path(path)
    try:
        meta = read_meta(path)
        if meta.get("kind") == "recording":
            return import_command(path, meta)
        plugin = dataset_registry().get("datasets", meta["dataset"])
    except (BenchError, KeyError):
        return f"delete {path} and build it again with 'python -m bench datasets build NAME'"
    stored = meta.get("params", {})
    preset = stored.get("preset")  # given as --imaging: the command line's default preset is not the plug-in's
    base = {"preset": preset} if preset is not None else {}

    def changes(profile: str) -> dict[str, Any]:
        defaults = params_dict(plugin.make_params(profile, base))
        return {k: v for k, v in stored.items() if k in defaults and defaults[k] != v}

    profile = min(PROFILES, key=lambda p: len(changes(p)))
    words = ["python", "-m", "bench", "datasets", "build", meta["dataset"], "--profile", profile, "--out",
             str(path.parent)] + (["--imaging", preset] if preset is not None else [])
    for key, value in changes(profile).items():
        text = ",".join(map(str, value)) if isinstance(value, list) else str(value)
        words += ["--set", f"{key}={text}"]
    if meta.get("calibration_file"):
        words += ["--calibration", meta["calibration_file"]]
    return " ".join(shlex.quote(w) for w in words)


def verify_entry(path: Path) -> None:
    """Raise :class:`DatasetError` naming the file and the rebuild command unless :func:`check_entry` passes."""
    problem = check_entry(path)
    if problem:
        raise DatasetError(f"{problem}; rebuild it with: {rebuild_command(path)}")


def read_meta(path: Path) -> dict[str, Any]:
    file = path / "meta.json"
    try:
        return json.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(f"{path} is not a dataset folder (no meta.json); build one with "
                           f"'python -m bench datasets build NAME'") from None
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{file} is not readable JSON ({exc}); rebuild the dataset") from None
