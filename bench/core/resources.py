"""What a job cost and where it ran: wall and CPU time, peak memory, threads, threading layer, load, machine, git commit.

Importing this module chooses numba's threading layer (:func:`choose_threading_layer`),
so every entry point that measures jobs has it set before the first parallel kernel.
"""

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

ROOT = Path(__file__).resolve().parents[2]
_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")
# numba's threading layer unless NUMBA_THREADING_LAYER names one (docs/benchmarking.md, "Threading layer").
THREADING_LAYER = "workqueue"


def choose_threading_layer() -> str:
    """Set numba's threading layer to ``THREADING_LAYER`` unless the environment chose one; returns the setting.

    The GNU OpenMP layer numba picks by default spin-waits between kernels,
    which on a machine shared with other work makes each call wait for its
    slowest thread; the workqueue layer sleeps instead. It takes effect at
    the first parallel kernel, so it must run before that; it is not
    thread-safe (no parallel kernel runs from two Python threads here).
    """
    import numba

    if not os.environ.get("NUMBA_THREADING_LAYER"):
        numba.config.THREADING_LAYER = THREADING_LAYER
    return numba.config.THREADING_LAYER


def threading_layer() -> str:
    """The numba threading layer in use; ``none`` before this process ran a parallel kernel."""
    numba = sys.modules.get("numba")
    if numba is None:
        return "none"
    try:
        return numba.threading_layer()
    except ValueError:  # not launched yet
        return "none"


def load_average() -> float:
    """The 1-minute load average of the machine (runnable processes; NaN where the OS does not say)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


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
    (torch's peak allocation on a CUDA device, NaN otherwise), ``threads``,
    ``threading_layer`` (numba's, ``none`` when no parallel kernel ran) and
    ``load_before`` / ``load_after`` (1-minute load average at entry and exit;
    above the core count, the timings are doubtful).
    """

    device: str = "cpu"
    wall_s: float = float("nan")
    cpu_s: float = float("nan")
    peak_mem_mb: float = float("nan")
    peak_gpu_mem_mb: float = float("nan")
    threads: int = 0
    threading_layer: str = "none"
    load_before: float = float("nan")
    load_after: float = float("nan")
    _start: tuple[float, float] = field(default=(0.0, 0.0), repr=False)

    def __enter__(self) -> "ResourceMeter":
        self.load_before = load_average()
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
        self.threading_layer = threading_layer()
        self.load_after = load_average()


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


choose_threading_layer()
