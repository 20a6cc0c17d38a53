"""Files the engine writes and shares between processes: writable outputs, content hashes, locks."""

from __future__ import annotations

import fcntl
import hashlib
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from bench.core.errors import BenchError

HASH_CHUNK_BYTES = 1 << 20


def _probe(folder: Path) -> None:
    """Create and delete a file in ``folder``: the only test that also sees read-only file systems."""
    with tempfile.TemporaryFile(dir=folder):
        pass


def writable_dir(path: Path, what: str, fix: str) -> Path:
    """``path`` created if needed and checked writable; one-line :class:`BenchError` otherwise.

    ``what`` names the folder in the message (``"results folder"``), ``fix``
    says how to choose another (``"choose another with --out DIR"``).
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise BenchError(f"{what} {path} cannot be created: a file is in the way; {fix}") from None
    except OSError as exc:
        raise BenchError(f"{what} {path} cannot be created ({exc.strerror}); {fix}") from None
    try:
        _probe(path)
    except OSError as exc:
        raise BenchError(f"{what} {path} is not writable ({exc.strerror}); {fix}") from None
    return path


def writable_file(path: Path, what: str, fix: str) -> Path:
    """``path`` checked writable as a file: its folder is :func:`writable_dir`, and it is not a folder."""
    path = Path(path)
    if path.is_dir():
        raise BenchError(f"{what} {path} is a folder; {fix}")
    writable_dir(path.parent, f"{what} {path}: its folder", fix)
    return path


def file_hash(path: Path) -> str:
    """blake2b (32-byte digest, hex) of the file's bytes, read in 1 MiB chunks."""
    digest = hashlib.blake2b(digest_size=32)
    with open(path, "rb") as file:
        while chunk := file.read(HASH_CHUNK_BYTES):
            digest.update(chunk)
    return digest.hexdigest()


@contextmanager
def exclusive(path: Path, *, wait: bool = True) -> Iterator[bool]:
    """Hold an exclusive ``flock`` on the lock file ``path`` while the block runs.

    Yields True once held; with ``wait = False`` yields False at once when
    another process holds it. The holder removes the file on release; a
    waiter that then finds its locked file gone (or replaced) tries again,
    so two processes never both hold ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            os.close(fd)
            yield False
            return
        try:
            held = os.stat(path)
            mine = os.fstat(fd)
            if (held.st_dev, held.st_ino) == (mine.st_dev, mine.st_ino):
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        os.write(fd, f"{os.getpid()}\n".encode())
        yield True
    finally:
        path.unlink(missing_ok=True)
        os.close(fd)


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(temporary_path)`` and move the file onto ``path`` in one step."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(temporary)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def read_tiff(file: Path, what: str, fix: str) -> np.ndarray:
    """The array in TIFF ``file``; a one-line :class:`DatasetError` naming ``what`` and ``fix`` when it is
    missing or unreadable."""
    import tifffile

    from bench.core.errors import DatasetError

    try:
        return tifffile.imread(file)
    except FileNotFoundError:
        raise DatasetError(f"{what} {file} does not exist; {fix}") from None
    except (OSError, ValueError, tifffile.TiffFileError) as exc:
        raise DatasetError(f"{what} {file} is not a readable TIFF ({exc}); {fix}") from None
