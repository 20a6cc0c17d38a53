"""The one thread policy of torch, numba and BLAS: one pool each, as many threads as cores this process may use, waiting passively.

On a shared machine (a laptop, a lab PC, a cluster node) a second process
that oversubscribes the cores costs more than its share when the thread
pools spin between parallel regions: an OpenMP thread that spins holds a
core its neighbour's threads wait for. So, before any of these libraries
loads its runtime, :func:`set_environment` fills in (never overrides):

* ``OMP_WAIT_POLICY=PASSIVE`` (torch's and BLAS' OpenMP: idle threads sleep), ``KMP_BLOCKTIME=0`` (Intel's);
* the pool sizes ``OMP_NUM_THREADS``, ``MKL_NUM_THREADS``, ``OPENBLAS_NUM_THREADS`` and ``NUMBA_NUM_THREADS``:
  :func:`policy_threads`, the cores of the process's CPU affinity (``taskset``, a batch scheduler's
  cpuset), or ``FIMIC_BENCH_THREADS`` where it is set;

and :func:`apply` sets torch's intra-op pool to that count, its inter-op pool
to one thread (no second pool beside the first) and numba's to the same count.
numba's threading layer is the sleeping workqueue (:mod:`bench.core.resources`).
docs/benchmarking.md gives the slowdowns measured with and without it.
"""

from __future__ import annotations

import os
import sys

from bench.core.errors import ParameterError

THREADS_VAR = "FIMIC_BENCH_THREADS"
WAITING = {"OMP_WAIT_POLICY": "PASSIVE", "KMP_BLOCKTIME": "0"}
POOL_SIZES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity; the CPU count where the OS has no affinity)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def policy_threads() -> int:
    """Threads per pool: ``FIMIC_BENCH_THREADS`` (a whole number ≥ 1) where set, else ``OMP_NUM_THREADS`` where
    the user (or a scheduler such as Ray) set it, else :func:`available_cores`."""
    text = os.environ.get(THREADS_VAR, "").strip()
    if not text:
        given = os.environ.get("OMP_NUM_THREADS", "").strip()
        return int(given) if given.isdigit() and int(given) >= 1 else available_cores()
    try:
        threads = int(text)
    except ValueError:
        threads = 0
    if threads < 1:
        raise ParameterError(f"{THREADS_VAR}={text!r}: give a whole number ≥ 1 of threads, or unset it to use "
                             f"the {available_cores()} cores this process may run on")
    return threads


def set_environment() -> dict[str, str]:
    """Fill in the policy's environment variables the user did not set; returns what was set.

    Takes effect only for runtimes not yet loaded: call it before torch, numpy
    or numba is imported (``bench/__init__.py`` does).
    """
    threads = str(policy_threads())
    wanted = {**WAITING, **{name: threads for name in POOL_SIZES}}
    chosen = {name: value for name, value in wanted.items() if not os.environ.get(name)}
    os.environ.update(chosen)
    return chosen


def apply(threads: int | None = None) -> int:
    """Size the pools of torch and numba (those loaded) to ``threads`` (default :func:`policy_threads`); returns it.

    torch's inter-op pool can only be sized before its first parallel work;
    later it keeps its size, and only the intra-op pool changes.
    """
    threads = policy_threads() if threads is None else threads
    if threads < 1:
        raise ParameterError(f"threads must be ≥ 1, not {threads}")
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(threads)
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:  # parallel work already ran: the inter-op pool exists
            pass
    numba = sys.modules.get("numba")
    if numba is not None:
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    return threads
