"""The sealed method contract: a method gets a plain reporting function, never the engine's scorer.

``run_sealed(call, monitor)`` runs ``call(report)`` (the method's
``reconstruct``) in a worker thread. ``report(iteration, volumes)`` is an
:class:`IterateReport`: it holds two C-level queues and nothing else, puts the
iterate on one and waits on the other while the calling thread scores it
with ``monitor`` (the :class:`bench.scoring.evaluation.Monitor`, which alone
holds the truth). So nothing a method can reach by attribute access from its
arguments leads to the truth, the evaluator or its own scores, and the
method is paused while its iterate is scored, as before: the monitor's
timing still excludes scoring from the method's time. An error of the
engine's side reaches the method as a fresh exception of the same type and
message, without the engine's frames.
"""

from __future__ import annotations

import threading
from queue import SimpleQueue
from typing import Any, Callable

_ITERATE, _RETURNED, _RAISED = "iterate", "returned", "raised"


class IterateReport:
    """``report(iteration, volumes)``: hands an iterate (an array or a function returning one) to the engine and
    returns nothing once it is scored; raises what the engine refused (a wrong shape, NaN voxels)."""

    __slots__ = ("_to_engine", "_from_engine")

    def __init__(self, to_engine: SimpleQueue, from_engine: SimpleQueue) -> None:
        self._to_engine, self._from_engine = to_engine, from_engine

    def __call__(self, iteration: int, volumes: Any) -> None:
        self._to_engine.put((_ITERATE, (iteration, volumes)))
        refused = self._from_engine.get()
        if refused is not None:
            raise refused


def _bare(exc: Exception) -> Exception:
    """A new exception of ``exc``'s type and message, with no traceback into the engine."""
    try:
        return type(exc)(*exc.args)
    except Exception:
        return RuntimeError(f"{type(exc).__name__}: {exc}")


def run_sealed(call: Callable[[IterateReport], Any], monitor: Callable[[int, Any], None]) -> Any:
    """``call(report)`` in a worker thread, each reported iterate scored here by ``monitor``; what ``call``
    returns, or its exception (KeyboardInterrupt included) raised again here."""
    to_engine: SimpleQueue = SimpleQueue()
    from_engine: SimpleQueue = SimpleQueue()

    def work() -> None:
        try:
            to_engine.put((_RETURNED, call(IterateReport(to_engine, from_engine))))
        except BaseException as exc:  # handed to the engine's thread, which raises it
            to_engine.put((_RAISED, exc))

    worker = threading.Thread(target=work, name="method", daemon=True)
    worker.start()
    while True:
        kind, payload = to_engine.get()
        if kind == _RETURNED:
            worker.join()
            return payload
        if kind == _RAISED:
            worker.join()
            raise payload
        try:
            monitor(*payload)
        except Exception as exc:
            from_engine.put(_bare(exc))
        else:
            from_engine.put(None)
