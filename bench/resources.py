"""What a job cost and where it ran: wall and CPU time, peak memory, threads, machine, git commit."""

from __future__ import annotations

import functools
import os
import platform
import resource
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")


def _reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS counter (Linux ≥ 4.0); False where that is not possible."""
    try:
        _CLEAR_REFS.write_text("5")
    except OSError:
        return False
    return True


def _peak_rss_mb() -> float:
    """Peak resident memory of this process, MiB: VmHWM, else getrusage's lifetime maximum."""
    try:
        for line in _STATUS.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024


def compute_threads() -> int:
    """Threads the numerical libraries may use: the largest of torch's and numba's settings.

    Falls back to the CPUs this process may run on when neither library is loaded.
    """
    counts = []
    if "torch" in sys.modules:
        counts.append(sys.modules["torch"].get_num_threads())
    if "numba" in sys.modules:
        counts.append(sys.modules["numba"].get_num_threads())
    if counts:
        return max(counts)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _cuda(device: str):
    """The torch module when ``device`` is a CUDA device and torch sees one, else None."""
    torch = sys.modules.get("torch")
    if not device.startswith("cuda") or torch is None or not torch.cuda.is_available():
        return None
    return torch


@dataclass
class ResourceMeter:
    """Context manager measuring one job: ``with ResourceMeter("cpu") as meter: ...``.

    Attributes after the block: ``wall_s``, ``cpu_s`` (process CPU time of all
    threads), ``peak_mem_mb`` (peak resident memory during the block where the
    kernel allows a reset, else since process start), ``peak_gpu_mem_mb``
    (torch's peak allocation on a CUDA device, NaN otherwise) and ``threads``.
    """

    device: str = "cpu"
    wall_s: float = float("nan")
    cpu_s: float = float("nan")
    peak_mem_mb: float = float("nan")
    peak_gpu_mem_mb: float = float("nan")
    threads: int = 0
    _start: tuple[float, float] = field(default=(0.0, 0.0), repr=False)

    def __enter__(self) -> "ResourceMeter":
        _reset_peak_rss()
        torch = _cuda(self.device)
        if torch is not None:
            torch.cuda.reset_peak_memory_stats()
        self._start = (time.perf_counter(), time.process_time())
        return self

    def __exit__(self, *exc_info: object) -> None:
        wall, cpu = self._start
        torch = _cuda(self.device)
        if torch is not None:
            torch.cuda.synchronize()
            self.peak_gpu_mem_mb = torch.cuda.max_memory_allocated() / 2**20
        self.wall_s = time.perf_counter() - wall
        self.cpu_s = time.process_time() - cpu
        self.peak_mem_mb = _peak_rss_mb()
        self.threads = compute_threads()


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


@functools.lru_cache(maxsize=None)
def machine(device: str = "cpu") -> str:
    """One-line description: host, CPU model and count, and the GPU for a CUDA ``device``."""
    text = f"{platform.node()} | {_cpu_model()} | {os.cpu_count()} CPUs | {platform.system()} {platform.release()}"
    torch = _cuda(device)
    if torch is not None:
        text += f" | {torch.cuda.get_device_name(torch.device(device))}"
    return text


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(
            ["git", "--no-optional-locks", *args], cwd=ROOT, capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


@functools.lru_cache(maxsize=None)
def git_commit() -> str:
    """The checkout's commit hash, ``-dirty`` when files differ from it (uncommitted or
    untracked, not ignored); ``unknown`` without git."""
    commit = _git("rev-parse", "HEAD")
    if not commit:
        return "unknown"
    changes = _git("status", "--porcelain")
    return f"{commit}-dirty" if changes else commit
