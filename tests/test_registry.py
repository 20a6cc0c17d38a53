"""Plug-in discovery: folders, entry points, broken and duplicate plug-ins."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import textwrap
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest

from bench.core import registry as plugin_registry
from bench.core.errors import BenchError
from bench.core.plugins import Method, Metric

ROOT = Path(__file__).resolve().parent.parent

METHOD = '''
from dataclasses import dataclass
from bench.core.plugins import Method


@dataclass(frozen=True)
class Params:
    iterations: int = 10


class {cls}(Method):
    name = "{name}"
    description = "test method"
    Params = Params
'''


def write(folder: Path, kind: str, filename: str, text: str) -> Path:
    path = folder / kind / filename
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))
    return path


def test_a_plugin_file_in_a_folder_is_found(tmp_path):
    write(tmp_path, "methods", "alpha.py", METHOD.format(cls="Alpha", name="alpha"))
    write(tmp_path, "methods", "template_beta.py", METHOD.format(cls="Beta", name="beta"))
    write(tmp_path, "methods", "_helper.py", METHOD.format(cls="Gamma", name="gamma"))
    registry = plugin_registry.discover([tmp_path], use_entry_points=False)
    assert registry.names("methods") == ["alpha"]
    cls = registry.get("methods", "alpha")
    assert issubclass(cls, Method) and cls.make_params("paper").iterations == 10
    assert cls.__module__.startswith("bench._plugins.methods.")
    assert registry.problems == []


def test_the_folder_of_an_environment_variable_is_searched(tmp_path, monkeypatch):
    write(tmp_path, "methods", "delta.py", METHOD.format(cls="Delta", name="delta"))
    monkeypatch.setenv(plugin_registry.EXTRA_PATH_VAR, str(tmp_path))
    assert tmp_path in plugin_registry.plugin_folders()
    assert "delta" in plugin_registry.discover(plugin_registry.plugin_folders()[1:], use_entry_points=False).names("methods")


def test_an_entry_point_plugin_is_found(tmp_path, monkeypatch):
    (tmp_path / "third_party_fimic.py").write_text(textwrap.dedent(METHOD.format(cls="Outside", name="outside")))
    monkeypatch.syspath_prepend(str(tmp_path))
    points = {
        "bench.methods": [
            EntryPoint("outside", "third_party_fimic:Outside", "bench.methods"),
            EntryPoint("missing", "no_such_module_fimic:Thing", "bench.methods"),
            EntryPoint("wrongkind", "pathlib:Path", "bench.methods"),
        ]
    }
    monkeypatch.setattr(plugin_registry, "entry_points", lambda group: points.get(group, []))
    registry = plugin_registry.discover([], use_entry_points=True)
    assert registry.names("methods") == ["outside"]
    assert any("missing" in p and "ModuleNotFoundError" in p for p in registry.problems)
    assert any("wrongkind" in p and "not a Method subclass" in p for p in registry.problems)
    sys.modules.pop("third_party_fimic", None)


def test_broken_files_are_reported_and_do_not_stop_the_others(tmp_path):
    write(tmp_path, "methods", "good.py", METHOD.format(cls="Good", name="good"))
    syntax = write(tmp_path, "methods", "syntax.py", "def broken(:\n    pass\n")
    missing = write(tmp_path, "methods", "needs.py", "import no_such_package_fimic\n")
    raising = write(tmp_path, "metrics", "raises.py", "raise RuntimeError('bad at import')\n")
    registry = plugin_registry.discover([tmp_path], use_entry_points=False)
    assert registry.names("methods") == ["good"]
    problems = "\n".join(registry.problems)
    assert f"{syntax}: SyntaxError" in problems
    assert f"{missing}: ModuleNotFoundError" in problems and "no_such_package_fimic" in problems
    assert f"{raising}: RuntimeError: bad at import" in problems
    assert len(registry.problems) == 3


def test_duplicate_names_are_reported(tmp_path):
    write(tmp_path, "methods", "first.py", METHOD.format(cls="First", name="same"))
    second = write(tmp_path, "methods", "second.py", METHOD.format(cls="Second", name="same"))
    registry = plugin_registry.discover([tmp_path], use_entry_points=False)
    assert registry.names("methods") == ["same"]
    assert registry.get("methods", "same").__name__ == "First"
    assert len(registry.problems) == 1
    assert str(second) in registry.problems[0] and "duplicate method name 'same'" in registry.problems[0]
    assert "first.py" in registry.problems[0]


def test_nameless_plugins_and_non_dataclass_params_are_reported(tmp_path):
    write(tmp_path, "methods", "odd.py", '''
        from bench.core.plugins import Method

        class Nameless(Method):
            description = "no name"

        class BadParams(Method):
            name = "badparams"
            Params = dict
    ''')
    registry = plugin_registry.discover([tmp_path], use_entry_points=False)
    assert registry.names("methods") == []
    assert any("Nameless has no 'name'" in p for p in registry.problems)
    assert any("BadParams.Params is not a dataclass" in p for p in registry.problems)


def test_unknown_names_list_the_available_ones(tmp_path):
    write(tmp_path, "methods", "alpha.py", METHOD.format(cls="Alpha", name="alpha"))
    registry = plugin_registry.discover([tmp_path], use_entry_points=False)
    with pytest.raises(BenchError, match=r"unknown method 'omega'; available: alpha"):
        registry.get("methods", "omega")


def test_the_repository_metrics_load_and_the_template_is_skipped():
    registry = plugin_registry.discover([plugin_registry.ROOT], use_entry_points=False)
    assert {"ssim", "psnr", "nrmse", "mse", "fwhm"} <= set(registry.names("metrics"))
    for name in ("ssim", "psnr", "nrmse", "mse", "fwhm"):
        cls = registry.get("metrics", name)
        assert issubclass(cls, Metric) and cls.make_params("quick").normalisation == "percentile"
    assert "template" not in registry.names("methods")
    assert not [p for p in registry.problems if "/metrics/" in p]


def test_no_plugin_file_caches_numba_kernels():
    """numba's cache records the module a kernel was compiled in; a plug-in file has two names (the registry's
    and a direct import's), so its cached kernels would break the other: kernels live in engine modules."""
    for kind in ("methods", "datasets", "metrics"):
        for path in sorted((ROOT / kind).glob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.keyword) and node.arg == "cache" and getattr(node.value, "value", False):
                    raise AssertionError(f"{path}: a numba kernel with cache=True (move it into bench/)")


@pytest.mark.slow
def test_a_direct_import_of_a_plugin_file_does_not_break_the_registry(tmp_path):
    """The trap: `import methods.rld` in a script, then a `bench` run loading rld through the registry."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    direct = ("import sys, numpy as np; sys.path.insert(0, %r); import methods.rld as m; "
              "v = np.ones(8, np.float32); m.multiplicative_update(v, np.full(8, 2, np.float32), "
              "np.ones(8, np.float32), 1.0); assert (v == 2).all()") % str(ROOT)
    through_registry = ("import numpy as np; from bench.core.registry import default_registry; "
                        "import sys; rld = sys.modules[default_registry().get('methods', 'rld').__module__]; "
                        "v = np.ones(8, np.float32); rld.multiplicative_update(v, np.full(8, 3, np.float32), "
                        "np.ones(8, np.float32), 1.0); assert (v == 3).all()")
    for code in (direct, through_registry, direct):
        result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                                timeout=300)
        assert result.returncode == 0, result.stderr[-2000:]
