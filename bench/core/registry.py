"""Plug-in registry: the files of ``methods/``, ``datasets/``, ``metrics/`` and entry points.

Plug-in files are imported under the private namespace ``bench._plugins.<kind>``
so that the folders never shadow installed packages (Hugging Face's
``datasets``). A file that fails to import, or declares a duplicate name, is
reported with its path and error and skipped; the others still load.
Third-party plug-ins register through the entry-point groups
``bench.methods``, ``bench.datasets`` and ``bench.metrics``.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import inspect
import os
import sys
import traceback
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path

from bench.core.errors import BenchError
from bench.core.params import field_types
from bench.core.plugins import Dataset, Method, Metric, Plugin

KINDS: dict[str, type[Plugin]] = {"methods": Method, "datasets": Dataset, "metrics": Metric}
ROOT = Path(__file__).resolve().parents[2]
# An installed wheel carries the repository's plug-in folders as bench/builtin/{methods,datasets,metrics}.
INSTALLED_PLUGINS = Path(__file__).resolve().parents[1] / "builtin"
# Extra plug-in folders, os.pathsep-separated; each may hold methods/, datasets/, metrics/.
EXTRA_PATH_VAR = "FIMIC_BENCH_PLUGIN_PATH"
PROBLEM = "problem"
"""The pseudo plug-in of the runner's own settings (``--set problem.binning=2``): a name no dataset may take."""


@dataclass
class Registry:
    """Plug-in classes by kind and name, and the problems met while loading them."""

    plugins: dict[str, dict[str, type[Plugin]]] = field(default_factory=lambda: {k: {} for k in KINDS})
    problems: list[str] = field(default_factory=list)

    def get(self, kind: str, name: str) -> type[Plugin]:
        """The plug-in class ``name`` of ``kind``; a clear error lists the known ones."""
        found = self.plugins[kind]
        if name not in found:
            singular = kind[:-1]
            raise BenchError(f"unknown {singular} {name!r}; available: {', '.join(sorted(found)) or 'none'}")
        return found[name]

    def names(self, kind: str) -> list[str]:
        return sorted(self.plugins[kind])

    def _add(self, kind: str, cls: type[Plugin], origin: str) -> None:
        if not cls.name:
            self.problems.append(f"{origin}: {cls.__name__} has no 'name'; skipped")
            return
        if cls.name in self.plugins[kind]:
            other = inspect.getsourcefile(self.plugins[kind][cls.name]) or "?"
            self.problems.append(f"{origin}: duplicate {kind[:-1]} name {cls.name!r} (also in {other}); skipped")
            return
        if not dataclasses.is_dataclass(cls.Params):
            self.problems.append(f"{origin}: {cls.__name__}.Params is not a dataclass; skipped")
            return
        self.plugins[kind][cls.name] = cls


def _plugin_classes(module: object, base: type[Plugin]) -> list[type[Plugin]]:
    """Classes defined in ``module`` that subclass ``base`` (not imported ones)."""
    return [
        obj
        for obj in vars(module).values()
        if inspect.isclass(obj) and issubclass(obj, base) and obj is not base
        and obj.__module__ == module.__name__ and not obj.__name__.startswith("_")
    ]


def _load_file(path: Path, kind: str, registry: Registry) -> None:
    module_name = f"bench._plugins.{kind}.{path.parent.parent.name}_{path.stem}".replace("-", "_")
    try:
        spec = importlib.util.spec_from_file_location(module_name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[module_name] = module
        spec.loader.exec_module(module)
    except Exception as exc:  # a broken plug-in must not break the others
        sys.modules.pop(module_name, None)
        last = traceback.extract_tb(exc.__traceback__)[-1]
        registry.problems.append(f"{path}: {type(exc).__name__}: {exc} (line {last.lineno})")
        return
    for cls in _plugin_classes(module, KINDS[kind]):
        registry._add(kind, cls, str(path))


def builtin_folder() -> Path:
    """The folder holding the built-in ``methods/``, ``datasets/``, ``metrics/``: ``bench/builtin`` in an
    installed wheel, else the repository root (a checkout or an editable install)."""
    return INSTALLED_PLUGINS if INSTALLED_PLUGINS.is_dir() else ROOT


def plugin_folders() -> list[Path]:
    """The built-in plug-ins' folder and every folder named in ``$FIMIC_BENCH_PLUGIN_PATH``."""
    extra = [Path(p) for p in os.environ.get(EXTRA_PATH_VAR, "").split(os.pathsep) if p]
    return [builtin_folder(), *extra]


def discover(folders: list[Path] | None = None, *, use_entry_points: bool = True) -> Registry:
    """Load every plug-in file below ``folders`` and every entry point."""
    registry = Registry()
    for folder in folders if folders is not None else plugin_folders():
        for kind in KINDS:
            directory = Path(folder) / kind
            if directory.is_dir():
                for path in sorted(directory.glob("*.py")):
                    if not path.name.startswith(("_", "template")):
                        _load_file(path, kind, registry)
    if use_entry_points:
        for kind, base in KINDS.items():
            for ep in entry_points(group=f"bench.{kind}"):
                try:
                    cls = ep.load()
                except Exception as exc:
                    registry.problems.append(f"entry point {ep.name} = {ep.value}: {type(exc).__name__}: {exc}")
                    continue
                if not (inspect.isclass(cls) and issubclass(cls, base)):
                    registry.problems.append(f"entry point {ep.name} = {ep.value}: not a {base.__name__} subclass")
                    continue
                registry._add(kind, cls, f"entry point {ep.value}")
    return registry


_cached: Registry | None = None


def default_registry() -> Registry:
    """The registry of the repository's folders and installed entry points (loaded once)."""
    global _cached
    if _cached is None:
        _cached = discover()
        for folder in plugin_folders()[1:]:
            if not folder.is_dir():
                print(f"warning: ${EXTRA_PATH_VAR} names {folder}, which is not a folder: no plug-ins are loaded "
                      f"from it", file=sys.stderr)
        for problem in _cached.problems:
            print(f"warning: plug-in skipped: {problem}", file=sys.stderr)
    return _cached


def describe_params(cls: type[Plugin]) -> list[str]:
    """``name: type = default`` lines, with the quick-profile override where one exists."""
    lines = []
    quick = cls.profiles.get("quick", {})
    defaults = cls.Params()
    for name, kind in field_types(cls.Params).items():
        text = f"{name}: {getattr(kind, '__name__', str(kind))} = {getattr(defaults, name)!r}"
        if name in quick:
            text += f"  (quick: {quick[name]!r})"
        lines.append(text)
    return lines


def cli_list() -> int:
    """Print every plug-in with its description and parameters."""
    registry = default_registry()
    for kind in KINDS:
        print(f"{kind}:")
        for name in registry.names(kind):
            cls = registry.plugins[kind][name]
            print(f"  {name}: {cls.description}")
            for line in describe_params(cls):
                print(f"      {line}")
    if registry.problems:
        print("skipped plug-ins:")
        for problem in registry.problems:
            print(f"  {problem}")
    return 0
