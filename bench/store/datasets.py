"""Synthetic datasets on disk: each built once per parameter set, and the ``datasets`` command line.

An entry is a folder ``<root>/<name>-<key>`` where ``key`` hashes the plug-in
name, its resolved parameters and :data:`bench.store.entries.SYNTHESIS_VERSION`;
it is built and published whole by :mod:`bench.store.entries` and loaded by
:mod:`bench.store.loading`. Per instant i it holds

* ``sensor_t{i}.tif``: the full sensor, uint16 (H, W);
* ``views_t{i}.tif``: the elemental images, uint16 (n_views, 454, 454) in
  ``meta["views"]`` order (``geometry.view_numbers``);
* ``gt_t{i}.mat``: ``volume`` float32 [z, y, x] on the eval grid and the axes
  ``x_um``, ``y_um``, ``z_um``;

and once ``convergence.csv``, ``convergence.png``, ``calibration.csv`` and
``meta.json``. Pixel values are line integrals ∫E dz in µm times one
``intensity_scale`` (per µm) shared by all instants of the entry: 65535
over the brightest sensor pixel of any instant. :func:`bench.store.loading.load_problem`
divides by it, so loaded images do not depend on the 16-bit scaling.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from contextvars import ContextVar
from pathlib import Path
from typing import Any, Mapping

import scipy.io
import tifffile

from bench.simulation import imaging
from bench.core.errors import BenchError, DatasetError, ParameterError
from bench.core.files import exclusive, file_hash, writable_dir
from bench.core.geometry import FIMicGeometry
from bench.core.params import params_dict, parse_assignments
from bench.simulation.presets import with_preset
from bench.simulation.synthesis import SyntheticCase, convergence_table, ground_truth, plot_convergence, warn_leaving_beamlets
from bench.store.entries import (SYNTHESIS_VERSION, announce, build_folder, check_entry, code_version,
                                  dataset_registry, is_complete, publish, read_meta, rebuild_command,
                                  remove_stale_builds, seal,
                                  verify_entry)


# --------------------------------------------------------------------------- writing
def write_synthetic(name: str, description: str, case: SyntheticCase, out_dir: Path, *, progress: bool = True,
                    geometry: FIMicGeometry | None = None) -> dict[str, Any]:
    """Render every instant of ``case`` and write the entry's files into ``out_dir``; return its meta."""
    out_dir = Path(out_dir)
    geometry = geometry or build_geometry()
    params = case.params
    beamlets = params.beamlet_array()
    grid = params.eval_grid()
    renderings, volumes, truth_s = [], [], []
    for i, t in enumerate(case.times_s):
        warn_leaving_beamlets(case, i, name)
        tags, amplitude = imaging.tag_state(params, beamlets, case.times_s, i)
        renderings.append(imaging.render_clean(params, tags, amplitude, geometry, transport=case.transport(t),
                                               progress=progress, label=f"{name} t{i} images"))
        start = time.perf_counter()
        volumes.append(amplitude * ground_truth(tags, grid, flow=case.flow, t_s=t, max_step_s=case.max_step_s,
                                                stride=params.map_stride, progress=progress))
        truth_s.append(time.perf_counter() - start)
    methods_geometry, calibration_error = imaging.perturbed_calibration(
        geometry, offset_rms_px=params.calibration_error_px, tilt_rms=params.calibration_tilt_error,
        seed=params.calibration_seed, depth_um=grid.bounds_um[2][1] - grid.bounds_um[2][0])
    try:
        recording = imaging.record(renderings, methods_geometry, params,
                                   dye_depth_um=beamlets.z_range_um[1] - beamlets.z_range_um[0])
    except DatasetError as exc:
        raise DatasetError(f"{name}: {exc}") from None
    files = ["calibration.csv", "calibration_true.csv"]
    for i, volume in enumerate(volumes):
        tifffile.imwrite(out_dir / f"sensor_t{i}.tif", recording.sensors[i])
        tifffile.imwrite(out_dir / f"views_t{i}.tif", recording.views[i])
        scipy.io.savemat(out_dir / f"gt_t{i}.mat", {
            "volume": volume, "x_um": grid.axis_um("x"), "y_um": grid.axis_um("y"), "z_um": grid.axis_um("z"),
            "t_s": case.times_s[i],
        })
        files += [f"sensor_t{i}.tif", f"views_t{i}.tif", f"gt_t{i}.mat"]
    if recording.reference is not None:
        tifffile.imwrite(out_dir / recording.meta["reference"], recording.reference)
        files.append(recording.meta["reference"])
    methods_geometry.to_csv(out_dir / "calibration.csv")
    geometry.to_csv(out_dir / "calibration_true.csv")
    if params.renderer == "montecarlo":
        table = convergence_table([r.history for r in renderings])
        table.to_csv(out_dir / "convergence.csv", index=False, float_format="%.8g")
        plot_convergence(table, params.tolerance, out_dir / "convergence.png", times_s=list(case.times_s))
        files += ["convergence.csv", "convergence.png"]
    meta = {
        "dataset": name,
        "description": description,
        "synthesis_version": SYNTHESIS_VERSION,
        "params": params_dict(params),
        "seed": params.seed,
        "times_s": list(case.times_s),
        "rk4_max_step_s": case.max_step_s if math.isfinite(case.max_step_s) else None,
        "flow": dict(case.flow_info),
        "renderer": params.renderer,
        **recording.meta,
        "psf": imaging.psf_meta(params),
        "calibration_error": calibration_error,
        "beamlets": [dataclasses.asdict(b) for b in beamlets.beamlets],
        "beamlet_z_range_um": list(beamlets.z_range_um),
        "crossings_um": params.crossings_um().tolist(),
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


# --------------------------------------------------------------------------- cache
def _file_digests(params: Any) -> dict[str, str]:
    """sha256 of every existing file named by a ``*_file`` parameter (so edits rebuild the entry)."""
    digests = {}
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if f.name.endswith("_file") and isinstance(value, str) and value and Path(value).is_file():
            digests[f.name] = hashlib.sha256(Path(value).read_bytes()).hexdigest()
    return digests


def cache_key(name: str, params: Any, calibration_hash: str = "") -> str:
    """Short hash of (name, params as JSON, SYNTHESIS_VERSION, input file digests, calibration file hash)."""
    inputs = {"dataset": name, "params": params_dict(params), "synthesis_version": SYNTHESIS_VERSION,
              "files": _file_digests(params)}
    if calibration_hash:  # the default calibration keeps the keys of entries built before --calibration
        inputs["calibration"] = calibration_hash
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:12]


def dataset_path(name: str, *, root: Path, overrides: Mapping[str, Any] | None = None,
                 profile: str = "paper", calibration: Path | None = None) -> Path:
    """The folder of the entry ``name`` with these parameters and calibration CSV (built or not)."""
    plugin = dataset_registry().get("datasets", name)
    params = plugin.make_params(profile, overrides)
    return Path(root) / f"{name}-{cache_key(name, params, file_hash(calibration) if calibration else '')}"


_BUILD_CALIBRATION: ContextVar[FIMicGeometry | None] = ContextVar("build_calibration", default=None)


def build_geometry() -> FIMicGeometry:
    """The calibration of the build in progress: ``--calibration FILE``, else thesis Table 2.1."""
    return _BUILD_CALIBRATION.get() or FIMicGeometry.default()


def _rendered_with(entry: Path) -> FIMicGeometry:
    """The calibration that rendered an entry: ``calibration_true.csv`` where the methods get a perturbed
    ``calibration.csv``, else ``calibration.csv``."""
    true = entry / "calibration_true.csv"
    return FIMicGeometry.from_csv(true if true.is_file() else entry / "calibration.csv")


def ensure_dataset(name: str, *, root: Path, overrides: Mapping[str, Any] | None = None, profile: str = "paper",
                   progress: bool = True, calibration: Path | None = None) -> Path:
    """The folder of dataset ``name`` with these parameters, built first if absent or if it fails verification.

    ``name`` may also be a recording imported under ``root`` (:func:`bench.store.recording.find_recording`): its
    entry is verified and returned as it is.

    ``calibration`` is a calibration CSV to render with (None: thesis Table
    2.1). Building holds the entry's lock (a second process waits, then
    uses the result), happens in a temporary folder inside ``root`` that is
    renamed into place when complete and removed on any error or interrupt;
    content hashes of every file are then added to ``meta.json``. An entry
    that fails :func:`check_entry` (changed, damaged, or built before the
    hashes existed) is rebuilt, and that is announced on stderr. Temporary
    folders of interrupted builds are removed (:func:`remove_stale_builds`).
    """
    if name not in dataset_registry().plugins["datasets"]:
        from bench.store.recording import find_recording

        recorded = find_recording(name, root)
        if recorded is not None:  # an imported recording: found, verified, never built
            verify_entry(recorded)
            return recorded
    plugin = dataset_registry().get("datasets", name)
    params = plugin.make_params(profile, overrides)
    geometry = FIMicGeometry.from_csv(calibration) if calibration is not None else None
    calibration_hash = file_hash(calibration) if calibration is not None else ""
    root = Path(root)
    final = root / f"{name}-{cache_key(name, params, calibration_hash)}"
    if is_complete(final) and check_entry(final) is None:
        return final
    writable_dir(root, "dataset folder", "choose another with --out DIR ('datasets build'), --data DIR ('run', "
                                         "'sweep') or $FIMIC_BENCH_DATA")
    with exclusive(root / f".{final.name}.lock"):
        remove_stale_builds(root)
        problem = check_entry(final) if is_complete(final) else None
        if is_complete(final) and problem is None:  # built by another process while this one waited
            return final
        if problem:
            announce(f"rebuilding {final}: {problem}")
        with build_folder(root, final) as work:
            token = _BUILD_CALIBRATION.set(geometry)
            try:
                plugin().build(params, work, progress=progress)
            finally:
                _BUILD_CALIBRATION.reset(token)
            if not is_complete(work):
                raise DatasetError(f"dataset plug-in {name!r} did not write meta.json and its files")
            if geometry is not None and _rendered_with(work).views != geometry.views:
                raise DatasetError(f"dataset plug-in {name!r} ignored --calibration: its build must render with "
                                   "bench.store.datasets.build_geometry()")
            seal(work, calibration, calibration_hash)
            publish(work, final, replace=True)  # a damaged or incomplete entry is replaced
    return final


# --------------------------------------------------------------------------- verification


# --------------------------------------------------------------------------- loading


# --------------------------------------------------------------------------- command line
def _build_overrides(name: str, assignments: list[str]) -> dict[str, str]:
    """``--set key=value`` of ``datasets build NAME``; ``NAME.key=value`` (as ``run`` writes it) is the same."""
    overrides = {}
    for key, value in parse_assignments(assignments).items():
        plugin, dot, field = key.rpartition(".")
        if dot and plugin != name:
            raise ParameterError(f"--set {key}={value}: this builds {name}; write {field}={value} "
                                 f"or {name}.{field}={value}")
        overrides[field] = value
    return overrides


def cli_build(name: str, *, root: Path, assignments: list[str], progress: bool, profile: str = "quick",
              calibration: Path | None = None, imaging: str | None = None) -> int:
    """``python -m bench datasets build NAME [--profile P] [--out DIR] [--set key=value ...] [--calibration F]
    [--imaging PRESET]`` (``imaging``: the preset unless ``--set preset=`` gives one)."""
    overrides = with_preset(dataset_registry().get("datasets", name), _build_overrides(name, assignments), imaging)
    path = dataset_path(name, root=root, overrides=overrides, profile=profile, calibration=calibration)
    existed = is_complete(path)
    problem = check_entry(path) if existed else None
    path = ensure_dataset(name, root=root, overrides=overrides, profile=profile, progress=progress,
                          calibration=calibration)
    meta = read_meta(path)
    reused = existed and problem is None
    print(f"{'reused' if reused else 'rebuilt' if existed else 'built'} {path}")
    if not reused:
        times = ", ".join(f"t{i} {s:.2f} s" for i, s in enumerate(meta["generation_s"]))
        sampled = any(meta.get("points_per_beamlet") or [])  # Monte Carlo renderer only
        print(f"{meta.get('params', {}).get('preset', 'no')} imaging; "
              + (f"points per beamlet {meta['points_per_beamlet']}; " if sampled else "")
              + f"generation {times}")
    return 0


def _entries(root: Path) -> list[Path]:
    """The entry folders in ``root`` (not the hidden temporary ones)."""
    if not Path(root).is_dir():
        return []
    return sorted(p for p in Path(root).glob("*-*") if p.is_dir() and not p.name.startswith("."))


def cli_verify(name: str | None, *, root: Path) -> int:
    """``python -m bench datasets verify [NAME] [--root DIR]``: 0 when every entry verifies, else 1.

    ``NAME`` is an entry (its folder name or path) or a dataset plug-in (its entries); none: every entry.
    """
    root = Path(root)
    entries = _entries(root)
    if name is not None:
        folder = next((p for p in (root / name, Path(name)) if (p / "meta.json").is_file()), None)
        entries = [folder] if folder else [e for e in entries if e.name.rpartition("-")[0] == name]
        if not entries:
            known = ", ".join(e.name for e in _entries(root)) or "none"
            raise DatasetError(f"no dataset entry {name!r} in {root}; entries there: {known}")
    if not entries:
        print(f"no datasets built in {root}")
        return 0
    failed = 0
    for entry in entries:
        problem = check_entry(entry)
        if problem is None:
            print(f"ok            {entry}")
            continue
        failed += 1
        word = "unverifiable" if problem.unverifiable else "FAILED"
        print(f"{word:<13} {entry}: {problem}; rebuild it with: {rebuild_command(entry)}")
    print(f"{len(entries) - failed} of {len(entries)} entries verified")
    return 1 if failed else 0


def cli_list(*, root: Path) -> int:
    """``python -m bench datasets list``: the plug-ins and the entries built in ``root``."""
    registry = dataset_registry()
    print("dataset plug-ins:")
    for name in registry.names("datasets"):
        print(f"  {name}: {registry.plugins['datasets'][name].description}")
    root = Path(root)
    entries = _entries(root)
    print(f"built in {root}:" if entries else f"no datasets built in {root}")
    for entry in entries:
        try:
            meta = read_meta(entry)
        except BenchError:
            continue
        print(f"  {entry.name}: {_entry_summary(meta, registry)}")
    return 0


def _entry_summary(meta: dict[str, Any], registry: Any) -> str:
    """Instants, points per beamlet, grid and the parameters that differ from the paper defaults; for an imported
    recording its instants, eval grid and source frames."""
    if meta.get("kind") == "recording":
        shape = meta.get("eval_grid", {}).get("shape") or ["?"]
        sources = [Path(s).name for s in meta.get("sources", [])]
        return (f"recording, times {meta.get('times_s')} s, grid {shape[0]}, contrast {meta.get('contrast')}, "
                f"imported from {', '.join(sources) or 'unknown files'}")
    params = meta.get("params", {})
    plugin = registry.plugins["datasets"].get(meta.get("dataset"))
    defaults = params_dict(plugin.Params()) if plugin is not None else {}
    changed = [f"{k}={v}" for k, v in params.items() if k in defaults and defaults[k] != v]
    text = (f"times {meta.get('times_s')} s, grid {params.get('grid')}, seed {meta.get('seed')}, "
            f"points/beamlet {meta.get('points_per_beamlet')}")
    return text + (f"; set {', '.join(changed)}" if changed else "; paper defaults")
