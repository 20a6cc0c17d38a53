"""The sealed method contract: nothing a method can reach from its arguments leads to the truth or its scores."""

from __future__ import annotations

import functools
import inspect
import types
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench.core.plugins import Method
from bench.core.problem import Reconstruction
from bench.core.truth import Truth
from bench.run.jobs import run_job
from bench.run.plan import Choice
from bench.run.sealed import IterateReport, run_sealed
from bench.scoring.evaluation import Evaluator, Monitor, Scores
from test_runner import FakeStore

DATASET_FOLDER = Path("/nonexistent/data/tiny_a-0123456789ab")


def reachable(*roots: object, limit: int = 200_000) -> list[tuple[str, object]]:
    """Every object reachable from ``roots`` by attribute access: instance attributes and slots, items of
    containers, closure cells, defaults, bound ``__self__``/``__func__``, partials' parts and exceptions'
    tracebacks and frames. Modules, classes and function globals are global state any code can import,
    so the walk does not enter them."""
    seen: set[int] = set()
    found: list[tuple[str, object]] = []
    todo: list[tuple[str, object]] = [(f"arg{i}", r) for i, r in enumerate(roots)]
    while todo and len(found) < limit:
        path, obj = todo.pop()
        if id(obj) in seen or isinstance(obj, (types.ModuleType, type)):
            continue
        seen.add(id(obj))
        found.append((path, obj))
        children: list[tuple[str, object]] = []
        if isinstance(obj, dict):
            children += [(f"{path}[{k!r}]", v) for k, v in obj.items()] + [(f"{path}.key", k) for k in obj]
        elif isinstance(obj, (list, tuple, set, frozenset)):
            children += [(f"{path}[{i}]", v) for i, v in enumerate(obj)]
        if isinstance(obj, (np.ndarray, str, bytes, int, float)):
            pass
        elif isinstance(obj, types.FunctionType):
            children += [(f"{path}.__closure__", c.cell_contents) for c in obj.__closure__ or ()
                         if _filled(c)]
            children += [(f"{path}.__defaults__", obj.__defaults__), (f"{path}.__kwdefaults__", obj.__kwdefaults__)]
        elif isinstance(obj, types.MethodType):
            children += [(f"{path}.__self__", obj.__self__), (f"{path}.__func__", obj.__func__)]
        elif isinstance(obj, functools.partial):
            children += [(f"{path}.func", obj.func), (f"{path}.args", obj.args), (f"{path}.keywords", obj.keywords)]
        elif isinstance(obj, BaseException):
            children += [(f"{path}.__traceback__", obj.__traceback__), (f"{path}.args", obj.args)]
        elif isinstance(obj, types.TracebackType):
            children += [(f"{path}.tb_frame", obj.tb_frame), (f"{path}.tb_next", obj.tb_next)]
        elif isinstance(obj, types.FrameType):
            children += [(f"{path}.f_locals", dict(obj.f_locals)), (f"{path}.f_back", obj.f_back)]
        else:
            attributes = getattr(obj, "__dict__", None)
            if isinstance(attributes, dict):
                children += [(f"{path}.{k}", v) for k, v in attributes.items()]
            for cls in type(obj).__mro__:
                for slot in getattr(cls, "__slots__", ()):
                    if hasattr(obj, slot):
                        children.append((f"{path}.{slot}", getattr(obj, slot)))
        todo.extend(children)
    return found


def _filled(cell: types.CellType) -> bool:
    try:
        cell.cell_contents
    except ValueError:
        return False
    return True


def forbidden(objects: list[tuple[str, object]], dataset_folder: Path) -> list[str]:
    """The paths that reach a Truth, an Evaluator or Monitor, a score table, or the dataset folder."""
    bad = []
    for path, obj in objects:
        if isinstance(obj, (Truth, Evaluator, Monitor, Scores)):
            bad.append(f"{path}: {type(obj).__name__}")
        elif isinstance(obj, pd.DataFrame):
            bad.append(f"{path}: a table")
        elif isinstance(obj, (str, Path)) and str(dataset_folder) in str(obj):
            bad.append(f"{path}: the dataset folder")
    return bad


class _Inspecting(Method):
    """Reports two iterates, one of them lazily, and records everything reachable from its arguments."""

    name = "inspecting"
    seen: list[tuple[str, object]] = []

    def reconstruct(self, problem, *, progress=None, monitor=None):
        stack = problem.meta["volumes"]
        monitor(1, stack)
        monitor(2, lambda: stack)
        try:
            monitor(3, stack[:1])
        except Exception as refused:  # the engine refuses a wrong shape: the error is reachable too
            error = refused
        type(self).seen = reachable(self, problem, progress, monitor, error)
        return Reconstruction(volumes=stack, iterations=2)


def _job(method: type[Method]):
    choice = Choice(method, method.make_params())
    return types.SimpleNamespace(method=choice, dataset=types.SimpleNamespace(name="tiny_a"), device="cpu")


def test_nothing_reachable_from_a_methods_arguments_is_the_truth_or_a_score(monkeypatch):
    problem, truth = FakeStore().load_case(DATASET_FOLDER, views=None, binning=4)
    metrics = [m(m.make_params()) for m in _metric_classes()]
    result = run_job(_job(_Inspecting), problem, truth, metrics, progress=True)
    assert result.columns["status"] == "ok", result.columns["error"]
    assert len(_Inspecting.seen) > 50  # the walk went somewhere: problem, geometry, images, the progress bar
    assert forbidden(_Inspecting.seen, DATASET_FOLDER) == []
    history = result.tables["history"]
    assert sorted(set(history["iteration"])) == [1, 2]  # both iterates were scored, the wrong one refused


def test_the_walk_finds_the_truth_behind_an_engine_object():
    """The check can fail: a Monitor handed over as the callback (as before the contract was sealed) is found."""
    problem, truth = FakeStore().load_case(DATASET_FOLDER, views=None, binning=4)
    monitor = Monitor(Evaluator([], problem, truth))
    bad = forbidden(reachable(monitor), DATASET_FOLDER)
    assert any("Truth" in line for line in bad) and any("Evaluator" in line for line in bad)
    assert forbidden(reachable(lambda: monitor), DATASET_FOLDER) != []  # and through a closure
    assert forbidden(reachable(str(DATASET_FOLDER / "gt_t0.mat")), DATASET_FOLDER) != []


def test_a_sealed_report_holds_two_queues_only():
    report = IterateReport.__new__(IterateReport)
    assert IterateReport.__slots__ == ("_to_engine", "_from_engine")
    assert not hasattr(report, "__dict__")


def test_run_sealed_returns_raises_and_scores_in_order():
    scored = []

    def method(report):
        report(1, "a")
        report(2, "b")
        return "done"

    assert run_sealed(method, lambda i, v: scored.append((i, v))) == "done"
    assert scored == [(1, "a"), (2, "b")]

    def refused(i, v):
        raise ValueError(f"iterate {i} refused")

    def method_catching(report):
        with pytest.raises(ValueError, match="iterate 1 refused") as caught:
            report(1, "a")
        frames, tb = [], caught.value.__traceback__
        while tb is not None:
            frames.append(tb.tb_frame.f_code.co_name)
            tb = tb.tb_next
        assert frames == ["method_catching", "__call__"]  # a fresh exception: no scoring frame behind it
        return "caught"

    assert run_sealed(method_catching, refused) == "caught"

    def interrupted(report):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sealed(interrupted, lambda i, v: None)


def _metric_classes():
    from bench.core.registry import default_registry

    registry = default_registry()
    return [registry.get("metrics", name) for name in ("ssim", "nrmse", "velocity")]


def test_the_contract_is_documented():
    doc = inspect.getdoc(Method)
    assert "monitor(iteration, volumes)" in doc
