"""Test-session set-up: under pytest-xdist, each worker takes its share of the cores.

The thread policy (bench/core/threads.py) gives every process as many threads
as the machine has cores; two xdist workers would then run four pools on two
cores. ``FIMIC_BENCH_THREADS`` is set here, before any test imports ``bench``,
unless the caller chose a value.
"""

import os

_workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _workers > 1:
    os.environ.setdefault("FIMIC_BENCH_THREADS", str(max(1, len(os.sched_getaffinity(0)) // _workers)))
