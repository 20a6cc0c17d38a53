"""The dataset cache on disk: build synthetic datasets once, load them as a ``Problem``.

An entry is a folder ``<root>/<name>-<key>`` where ``key`` hashes the plug-in
name, its resolved parameters and :data:`SYNTHESIS_VERSION`. It is built in a
hidden temporary folder inside ``root`` and renamed when complete, so an
entry is either whole or absent. Per instant i it holds

* ``sensor_t{i}.tif``: the full sensor, uint16 (H, W);
* ``views_t{i}.tif``: the elemental images, uint16 (n_views, 454, 454) in
  ``meta["views"]`` order (``geometry.view_numbers``);
* ``gt_t{i}.mat``: ``volume`` float32 [z, y, x] on the eval grid and the axes
  ``x_um``, ``y_um``, ``z_um``;

and once ``convergence.csv``, ``convergence.png``, ``calibration.csv`` and
``meta.json``. Pixel values are line integrals ∫E dz in µm times one
``intensity_scale`` (per µm) shared by all instants of the entry: 65535
over the brightest sensor pixel of any instant. :func:`load_problem`
divides by it, so loaded images do not depend on the 16-bit scaling.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import scipy.io
import tifffile

from bench.errors import BenchError, DatasetError
from bench.geometry import FIMicGeometry
from bench.flows import advect
from bench.params import make_params, params_dict, parse_assignments
from bench.problem import Beamlet, EvalGrid, Problem
from bench.synthesis import SyntheticCase, convergence_table, ground_truth, plot_convergence, render_instant
from bench.truth import Truth

# Bump when rendering, flows, ground truth or the file layout change: old entries are rebuilt.
SYNTHESIS_VERSION = 1
UINT16_MAX = 65535


def _registry():
    from bench.registry import default_registry

    return default_registry()


def code_version() -> str:
    """The git commit of the checkout (``-dirty`` when tracked files differ), else the package version."""
    from bench.resources import git_commit

    commit = git_commit()
    if commit != "unknown":
        return commit
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"fimic-bench {version('fimic-bench')}"
    except PackageNotFoundError:
        return "unknown"


# --------------------------------------------------------------------------- writing
def write_synthetic(name: str, description: str, case: SyntheticCase, out_dir: Path, *, progress: bool = True,
                    geometry: FIMicGeometry | None = None) -> dict[str, Any]:
    """Render every instant of ``case`` and write the entry's files into ``out_dir``; return its meta."""
    out_dir = Path(out_dir)
    geometry = geometry or FIMicGeometry.default()
    params = case.params
    beamlets = params.beamlet_array()
    grid = params.eval_grid()
    renderings, volumes, truth_s = [], [], []
    for i, t in enumerate(case.times_s):
        renderings.append(render_instant(beamlets, geometry, params=params, transport=case.transport(t),
                                         progress=progress, label=f"{name} t{i} images"))
        start = time.perf_counter()
        volumes.append(ground_truth(beamlets, grid, flow=case.flow, t_s=t, max_step_s=case.max_step_s,
                                    stride=params.map_stride, progress=progress))
        truth_s.append(time.perf_counter() - start)
    peak = max(float(r.sensor.max()) for r in renderings)
    if not peak > 0:
        raise DatasetError(f"{name}: no sample point reached the sensor; check the beamlets and the calibration")
    scale = UINT16_MAX / peak
    files = ["calibration.csv", "convergence.csv", "convergence.png"]
    for i, (rendering, volume) in enumerate(zip(renderings, volumes)):
        tifffile.imwrite(out_dir / f"sensor_t{i}.tif", _to_uint16(rendering.sensor, scale))
        tifffile.imwrite(out_dir / f"views_t{i}.tif", _to_uint16(rendering.views, scale))
        scipy.io.savemat(out_dir / f"gt_t{i}.mat", {
            "volume": volume, "x_um": grid.axis_um("x"), "y_um": grid.axis_um("y"), "z_um": grid.axis_um("z"),
            "t_s": case.times_s[i],
        })
        files += [f"sensor_t{i}.tif", f"views_t{i}.tif", f"gt_t{i}.mat"]
    geometry.to_csv(out_dir / "calibration.csv")
    table = convergence_table([r.history for r in renderings])
    table.to_csv(out_dir / "convergence.csv", index=False, float_format="%.8g")
    plot_convergence(table, params.tolerance, out_dir / "convergence.png", times_s=list(case.times_s))
    meta = {
        "dataset": name,
        "description": description,
        "synthesis_version": SYNTHESIS_VERSION,
        "params": params_dict(params),
        "seed": params.seed,
        "times_s": list(case.times_s),
        "rk4_max_step_s": case.max_step_s if math.isfinite(case.max_step_s) else None,
        "flow": dict(case.flow_info),
        "intensity_scale": scale,
        "intensity_unit": "uint16 value = line integral of E along z through the pixel (µm) × intensity_scale",
        "beamlets": [dataclasses.asdict(b) for b in beamlets.beamlets],
        "beamlet_z_range_um": list(beamlets.z_range_um),
        "views": list(geometry.view_numbers),
        "sensor_shape": list(geometry.sensor_shape),
        "ei_size_px": geometry.ei_size_px,
        "eval_grid": {"shape": list(grid.shape), "bounds_um": [list(b) for b in grid.bounds_um]},
        "blur_sigma_px": params.blur_sigma_px,
        "points_per_beamlet": [r.points_per_beamlet for r in renderings],
        "converged": [r.converged for r in renderings],
        "render_s": [r.seconds for r in renderings],
        "ground_truth_s": truth_s,
        "generation_s": [r.seconds + s for r, s in zip(renderings, truth_s)],
        "code_version": code_version(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "files": sorted(files),
    }
    (out_dir / "meta.json").write_text(json.dumps(meta, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    return meta


def _to_uint16(image: np.ndarray, scale: float) -> np.ndarray:
    return np.clip(np.rint(image * scale), 0, UINT16_MAX).astype(np.uint16)


# --------------------------------------------------------------------------- cache
def _file_digests(params: Any) -> dict[str, str]:
    """sha256 of every existing file named by a ``*_file`` parameter (so edits rebuild the entry)."""
    digests = {}
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if f.name.endswith("_file") and isinstance(value, str) and value and Path(value).is_file():
            digests[f.name] = hashlib.sha256(Path(value).read_bytes()).hexdigest()
    return digests


def cache_key(name: str, params: Any) -> str:
    """Short hash of (name, params as JSON, SYNTHESIS_VERSION, input file digests)."""
    text = json.dumps({"dataset": name, "params": params_dict(params), "synthesis_version": SYNTHESIS_VERSION,
                       "files": _file_digests(params)}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def dataset_path(name: str, *, root: Path, overrides: Mapping[str, Any] | None = None,
                 profile: str = "paper") -> Path:
    """The folder of the entry ``name`` with these parameters (built or not)."""
    plugin = _registry().get("datasets", name)
    params = plugin.make_params(profile, overrides)
    return Path(root) / f"{name}-{cache_key(name, params)}"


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


def _writable_root(root: Path) -> None:
    fix = "choose a writable folder with --out DIR (or $FIMIC_BENCH_DATA) or fix its permissions"
    try:
        root.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise DatasetError(f"dataset folder {root} cannot be created: a file is in the way; {fix}") from None
    except OSError as exc:
        raise DatasetError(f"dataset folder {root} cannot be created ({exc.strerror}); {fix}") from None
    if not os.access(root, os.W_OK | os.X_OK):
        raise DatasetError(f"dataset folder {root} is not writable; {fix}")


def ensure_dataset(name: str, *, root: Path, overrides: Mapping[str, Any] | None = None, profile: str = "paper",
                   progress: bool = True) -> Path:
    """The folder of dataset ``name`` with these parameters, built first if absent.

    Building happens in a temporary folder inside ``root`` that is renamed
    into place when complete and removed on any error or interrupt.
    """
    plugin = _registry().get("datasets", name)
    params = plugin.make_params(profile, overrides)
    root = Path(root)
    final = root / f"{name}-{cache_key(name, params)}"
    if is_complete(final):
        verify_entry(final)
        return final
    _writable_root(root)
    try:
        work = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=root))
    except OSError as exc:
        raise DatasetError(f"dataset folder {root} is not writable ({exc.strerror}); choose another with --out DIR") \
            from None
    try:
        plugin().build(params, work, progress=progress)
        if not is_complete(work):
            raise DatasetError(f"dataset plug-in {name!r} did not write meta.json and its files")
        work.chmod(0o777 & ~_umask())  # mkdtemp makes it private
        if final.exists():  # an incomplete leftover, or a concurrent build that just finished
            if is_complete(final):
                shutil.rmtree(work, ignore_errors=True)
                return final
            shutil.rmtree(final)
        os.replace(work, final)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return final


def verify_entry(path: Path) -> None:
    """Check every image's shape and dtype from its TIFF header against meta.json (cheap)."""
    meta = _read_meta(Path(path))
    n = int(meta["ei_size_px"])
    expected = {"sensor": tuple(meta["sensor_shape"]), "views": (len(meta["views"]), n, n)}
    for i in range(len(meta["times_s"])):
        for kind, shape in expected.items():
            file = Path(path) / f"{kind}_t{i}.tif"
            try:
                with tifffile.TiffFile(file) as tif:
                    found = (tuple(tif.series[0].shape), np.dtype(tif.series[0].dtype))
            except (OSError, ValueError, IndexError, tifffile.TiffFileError) as exc:
                raise DatasetError(f"{file} is not a readable TIFF ({exc}); delete {path} to rebuild it") from None
            if found != (shape, np.dtype(np.uint16)):
                raise DatasetError(f"{file}: found shape {found[0]} {found[1]}, expected {shape} uint16; "
                                   f"delete {path} to rebuild it")


# --------------------------------------------------------------------------- loading
def _read_meta(path: Path) -> dict[str, Any]:
    file = path / "meta.json"
    try:
        return json.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(f"{path} is not a dataset folder (no meta.json); build one with "
                           f"'python -m bench datasets build NAME'") from None
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{file} is not readable JSON ({exc}); rebuild the dataset") from None


def _read_stack(file: Path, shape: tuple[int, ...]) -> np.ndarray:
    try:
        stack = tifffile.imread(file)
    except FileNotFoundError:
        raise DatasetError(f"{file} is missing; rebuild the dataset") from None
    except (OSError, ValueError, tifffile.TiffFileError) as exc:
        raise DatasetError(f"{file} is not a readable TIFF ({exc}); rebuild the dataset") from None
    if stack.shape != shape or stack.dtype != np.uint16:
        raise DatasetError(f"{file}: found shape {stack.shape} {stack.dtype}, expected {shape} uint16 "
                           f"(views × EI × EI of the calibration); rebuild the dataset")
    return stack


def _read_volume(file: Path, shape: tuple[int, int, int]) -> np.ndarray:
    try:
        volume = scipy.io.loadmat(file, variable_names=["volume"]).get("volume")
    except FileNotFoundError:
        raise DatasetError(f"{file} is missing; rebuild the dataset") from None
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{file} is not a readable .mat file ({exc}); rebuild the dataset") from None
    if volume is None or volume.shape != shape:
        found = "no 'volume'" if volume is None else f"shape {volume.shape}"
        raise DatasetError(f"{file}: found {found}, expected a 'volume' of shape {shape} (eval grid)")
    return volume.astype(np.float32, copy=False)


# Keys of meta.json a method may read: the imaging, not the flow or the beamlets.
IMAGING_META = ("dataset", "description", "times_s", "views", "sensor_shape", "ei_size_px", "eval_grid",
                "intensity_scale", "intensity_unit", "blur_sigma_px", "synthesis_version", "code_version")


def load_problem(path: Path, *, views: tuple[int, ...] | None = None, binning: int = 1) -> Problem:
    """The entry at ``path`` as a :class:`Problem`: the selected views, binned, in µm (line integrals); no truth."""
    path = Path(path)
    meta = _read_meta(path)
    geometry = FIMicGeometry.from_csv(path / "calibration.csv")
    stored = geometry.view_numbers
    if list(stored) != list(meta.get("views", [])):
        raise DatasetError(f"{path}: calibration.csv uses views {list(stored)} but meta.json lists "
                           f"{meta.get('views')}; rebuild the dataset")
    chosen = geometry.subset(views)
    index = [stored.index(n) for n in chosen.view_numbers]
    scale = float(meta["intensity_scale"])
    shape = (len(stored), geometry.ei_size_px, geometry.ei_size_px)
    images = []
    for i in range(len(meta["times_s"])):
        stack = _read_stack(path / f"views_t{i}.tif", shape)[index].astype(np.float32) / np.float32(scale)
        images.append(FIMicGeometry.bin_image(stack, binning))
    return Problem(
        dataset=meta["dataset"],
        geometry=chosen.binned(binning),
        images=np.stack(images),
        times_s=np.asarray(meta["times_s"], dtype=np.float64),
        eval_grid=_eval_grid(meta),
        meta={k: meta[k] for k in IMAGING_META if k in meta},
    )


def _eval_grid(meta: dict[str, Any]) -> EvalGrid:
    return EvalGrid(tuple(meta["eval_grid"]["shape"]), tuple(tuple(b) for b in meta["eval_grid"]["bounds_um"]))


def load_truth(path: Path) -> Truth:
    """The ground truth of the entry at ``path``: volumes, beamlets and the flow's displacement (engine only)."""
    path = Path(path)
    meta = _read_meta(path)
    grid = _eval_grid(meta)
    volumes = np.stack([_read_volume(path / f"gt_t{i}.mat", grid.shape) for i in range(len(meta["times_s"]))])
    z_range = meta.get("beamlet_z_range_um")
    return Truth(
        volumes=volumes,
        beamlets=tuple(Beamlet(**b) for b in meta["beamlets"]),
        flow_map=_flow_map(meta),
        z_range_um=tuple(z_range) if z_range is not None else None,
    )


def load_case(path: Path, *, views: tuple[int, ...] | None = None, binning: int = 1) -> tuple[Problem, Truth]:
    """:func:`load_problem` and :func:`load_truth` of one entry."""
    return load_problem(path, views=views, binning=binning), load_truth(path)


def _flow_map(meta: dict[str, Any]) -> Callable[[np.ndarray, int, int], np.ndarray] | None:
    """Positions (µm) at instant j of points at instant i, by RK4 through the dataset's own flow."""
    plugin = _registry().plugins["datasets"].get(meta["dataset"])
    if plugin is None or not hasattr(plugin, "case"):
        return None
    case = plugin().case(make_params(plugin.Params, meta["params"], owner=meta["dataset"]))
    times = [float(t) for t in meta["times_s"]]

    def carry(points_um: np.ndarray, i: int, j: int) -> np.ndarray:
        return advect(case.flow, points_um, times[i], times[j], max_step_s=case.max_step_s)

    return carry


# --------------------------------------------------------------------------- command line
def cli_build(name: str, *, root: Path, assignments: list[str], progress: bool) -> int:
    """``python -m bench datasets build NAME [--out DIR] [--set key=value ...]``."""
    overrides = parse_assignments(assignments)
    path = dataset_path(name, root=root, overrides=overrides)
    reused = is_complete(path)
    path = ensure_dataset(name, root=root, overrides=overrides, progress=progress)
    meta = _read_meta(path)
    print(f"{'reused' if reused else 'built'} {path}")
    if not reused:
        times = ", ".join(f"t{i} {s:.2f} s" for i, s in enumerate(meta["generation_s"]))
        print(f"points per beamlet {meta['points_per_beamlet']}; generation {times}")
    return 0


def cli_list(*, root: Path) -> int:
    """``python -m bench datasets list``: the plug-ins and the entries built in ``root``."""
    registry = _registry()
    print("dataset plug-ins:")
    for name in registry.names("datasets"):
        print(f"  {name}: {registry.plugins['datasets'][name].description}")
    root = Path(root)
    entries = sorted(p for p in root.glob("*-*") if p.is_dir() and not p.name.startswith(".")) if root.is_dir() else []
    print(f"built in {root}:" if entries else f"no datasets built in {root}")
    for entry in entries:
        try:
            meta = _read_meta(entry)
        except BenchError:
            continue
        print(f"  {entry.name}: {_entry_summary(meta, registry)}")
    return 0


def _entry_summary(meta: dict[str, Any], registry: Any) -> str:
    """Instants, points per beamlet, grid and the parameters that differ from the paper defaults."""
    params = meta.get("params", {})
    plugin = registry.plugins["datasets"].get(meta.get("dataset"))
    defaults = params_dict(plugin.Params()) if plugin is not None else {}
    changed = [f"{k}={v}" for k, v in params.items() if k in defaults and defaults[k] != v]
    text = (f"times {meta.get('times_s')} s, grid {params.get('grid')}, seed {meta.get('seed')}, "
            f"points/beamlet {meta.get('points_per_beamlet')}")
    return text + (f"; set {', '.join(changed)}" if changed else "; paper defaults")
