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
import re
import shlex
import shutil
import socket
import sys
import tempfile
import time
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import numpy as np
import scipy.io
import tifffile
from tqdm.auto import tqdm

from bench import imaging
from bench.errors import BenchError, DatasetError, ParameterError
from bench.files import exclusive, file_hash, read_tiff, writable_dir
from bench.geometry import FIMicGeometry
from bench.flows import advect
from bench.params import make_params, params_dict, parse_assignments
from bench.plugins import PROFILES
from bench.preprocess import load_tag_images
from bench.presets import with_preset
from bench.problem import Beamlet, EvalGrid, Problem
from bench.synthesis import SyntheticCase, convergence_table, ground_truth, plot_convergence, warn_leaving_beamlets
from bench.truth import Truth

# Bump when rendering, flows, ground truth or the file layout change: old entries are rebuilt.
SYNTHESIS_VERSION = 2
STALE_BUILD_S = 3600.0  # a temporary build folder of another host left this long without a write is abandoned
_BUILD_NAME = re.compile(r"^\.(?P<entry>.+?)\.build-(?P<pid>\d+)@(?P<host>.+)\.[^.]+\.tmp$")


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
    plugin = _registry().get("datasets", name)
    params = plugin.make_params(profile, overrides)
    return Path(root) / f"{name}-{cache_key(name, params, file_hash(calibration) if calibration else '')}"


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


_BUILD_CALIBRATION: ContextVar[FIMicGeometry | None] = ContextVar("build_calibration", default=None)


def build_geometry() -> FIMicGeometry:
    """The calibration of the build in progress: ``--calibration FILE``, else thesis Table 2.1."""
    return _BUILD_CALIBRATION.get() or FIMicGeometry.default()


def _announce(text: str) -> None:
    tqdm.write(text, file=sys.stderr)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _newest_mtime(folder: Path) -> float:
    return max([folder.stat().st_mtime, *(p.stat().st_mtime for p in folder.rglob("*"))])


def _stale_reason(folder: Path, now: float) -> str | None:
    """Why the temporary build folder ``folder`` is abandoned, or None while its build may still run.

    One of this host whose process is gone is stale at once; one of another
    host, or named by an older version (no process id), after
    :data:`STALE_BUILD_S` without a write.
    """
    match = _BUILD_NAME.match(folder.name)
    if match and match["host"] == socket.gethostname():
        pid = int(match["pid"])
        return None if _process_alive(pid) else f"its build process {pid} is gone"
    idle_s = now - _newest_mtime(folder)
    return f"nothing was written in it for {idle_s / 3600:.1f} h" if idle_s > STALE_BUILD_S else None


def remove_stale_builds(root: Path) -> list[Path]:
    """Remove the temporary folders of interrupted builds in ``root`` (see :func:`_stale_reason`), saying why."""
    removed = []
    now = time.time()
    for folder in sorted(Path(root).glob(".*.tmp")):
        try:
            reason = _stale_reason(folder, now) if folder.is_dir() else None
        except FileNotFoundError:  # removed by its own build meanwhile
            continue
        if reason:
            shutil.rmtree(folder, ignore_errors=True)
            _announce(f"removed {folder}: left by an interrupted build ({reason})")
            removed.append(folder)
    return removed


def _work_folder(root: Path, final: Path) -> Path:
    """A new private temporary folder in ``root`` named after ``final``, this host and this process."""
    prefix = f".{final.name}.build-{os.getpid()}@{socket.gethostname()}."
    try:
        return Path(tempfile.mkdtemp(prefix=prefix, suffix=".tmp", dir=root))
    except OSError as exc:
        raise DatasetError(f"dataset folder {root} is not writable ({exc.strerror}); choose another with --out DIR") \
            from None


def _rendered_with(entry: Path) -> FIMicGeometry:
    """The calibration that rendered an entry: ``calibration_true.csv`` where the methods get a perturbed
    ``calibration.csv``, else ``calibration.csv``."""
    true = entry / "calibration_true.csv"
    return FIMicGeometry.from_csv(true if true.is_file() else entry / "calibration.csv")


def ensure_dataset(name: str, *, root: Path, overrides: Mapping[str, Any] | None = None, profile: str = "paper",
                   progress: bool = True, calibration: Path | None = None) -> Path:
    """The folder of dataset ``name`` with these parameters, built first if absent or if it fails verification.

    ``name`` may also be a recording imported under ``root`` (:func:`bench.recording.find_recording`): its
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
    if name not in _registry().plugins["datasets"]:
        from bench.recording import find_recording

        recorded = find_recording(name, root)
        if recorded is not None:  # an imported recording: found, verified, never built
            verify_entry(recorded)
            return recorded
    plugin = _registry().get("datasets", name)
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
            _announce(f"rebuilding {final}: {problem}")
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
                                   "bench.dataset_store.build_geometry()")
            _seal(work, calibration, calibration_hash)
            publish(work, final, replace=True)  # a damaged or incomplete entry is replaced
    return final


@contextmanager
def build_folder(root: Path, final: Path) -> Iterator[Path]:
    """A temporary folder in ``root`` to build entry ``final`` in (:func:`_work_folder`, so
    :func:`remove_stale_builds` finds it after a kill), removed on any error or interrupt."""
    work = _work_folder(root, final)
    try:
        yield work
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise


def publish(work: Path, final: Path, *, replace: bool) -> None:
    """Rename the complete build folder ``work`` to ``final``. Where ``final`` exists, ``replace`` moves it aside
    and removes it; otherwise ``work`` is dropped (another process published the same entry meanwhile)."""
    work.chmod(0o777 & ~_umask())  # mkdtemp makes it private
    if not final.exists():
        os.replace(work, final)
    elif replace:
        old = _work_folder(final.parent, final)
        os.replace(final, old / final.name)
        os.replace(work, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        shutil.rmtree(work, ignore_errors=True)


# --------------------------------------------------------------------------- verification
def _meta_hash(meta: Mapping[str, Any]) -> str:
    """Hash of meta.json's content but its own hash: any edit of the file shows."""
    text = json.dumps({k: v for k, v in meta.items() if k != "meta_hash"}, sort_keys=True, ensure_ascii=False)
    return hashlib.blake2b(text.encode(), digest_size=32).hexdigest()


def _seal(entry: Path, calibration: Path | None, calibration_hash: str) -> None:
    """Record the calibration file and the size and blake2b hash of every file in the entry's meta.json."""
    meta = _read_meta(entry)
    meta["calibration_file"] = str(Path(calibration).resolve()) if calibration is not None else ""
    meta["calibration_hash"] = calibration_hash
    meta["checksums"] = {name: {"size": (entry / name).stat().st_size, "blake2b": file_hash(entry / name)}
                         for name in meta["files"]}
    meta["meta_hash"] = _meta_hash(meta)
    text = json.dumps(meta, indent=2, ensure_ascii=False) + "\n"
    (entry / "meta.json").write_text(text, encoding="utf-8")


_VERIFIED: set[tuple[str, int, int]] = set()  # (file, size, mtime_ns) whose content hash matched, this process


def _verified(file: Path) -> tuple[str, int, int]:
    stat = file.stat()
    return str(file.resolve()), stat.st_size, stat.st_mtime_ns


def _check_headers(path: Path, meta: Mapping[str, Any]) -> str | None:
    """Every image's shape and dtype from its TIFF header against meta.json (what the hashes cannot name)."""
    n = int(meta["ei_size_px"])
    expected = {"sensor": tuple(meta["sensor_shape"]), "views": (len(meta["views"]), n, n)}
    for i in range(len(meta["times_s"])):
        for kind, shape in expected.items():
            file = path / f"{kind}_t{i}.tif"
            if file.name not in meta["files"]:
                continue
            try:
                with tifffile.TiffFile(file) as tif:
                    found = (tuple(tif.series[0].shape), np.dtype(tif.series[0].dtype))
            except (OSError, ValueError, IndexError, tifffile.TiffFileError) as exc:
                return f"{file} is not a readable TIFF ({exc})"
            if found != (shape, np.dtype(np.uint16)):
                return f"{file}: found shape {found[0]} {found[1]}, expected {shape} uint16"
    return None


@dataclass(frozen=True)
class EntryProblem:
    """Why an entry cannot be trusted; ``unverifiable`` when it only lacks content hashes (an older build)."""

    text: str
    unverifiable: bool = False

    def __str__(self) -> str:
        return self.text


def check_entry(path: Path) -> EntryProblem | None:
    """Why the entry at ``path`` cannot be trusted (a file changed, damaged or missing, or no hashes), or None.

    Image headers are checked, then the size and blake2b hash of every file
    listed in meta.json and meta.json's own hash. A file whose (size,
    mtime) already matched in this process is not read again.
    """
    path = Path(path)
    try:
        meta = _read_meta(path)
    except DatasetError as exc:
        return EntryProblem(str(exc))
    try:
        problem = _check_headers(path, meta)
    except (KeyError, TypeError, ValueError) as exc:
        return EntryProblem(f"{path / 'meta.json'} lacks or garbles {exc} (not written by this version)")
    if problem:
        return EntryProblem(problem)
    checksums = meta.get("checksums")
    if not checksums:
        return EntryProblem(f"{path} has no content hashes (built before they were recorded), so it cannot be "
                            "verified", unverifiable=True)
    if meta.get("meta_hash") != _meta_hash(meta):
        return EntryProblem(f"{path / 'meta.json'} was edited after the build (its content hash differs)")
    for name in meta["files"]:
        file, recorded = path / name, checksums.get(name)
        if recorded is None:
            return EntryProblem(f"{file} has no recorded content hash")
        try:
            seen = _verified(file)
        except FileNotFoundError:
            return EntryProblem(f"{file} is missing")
        if seen in _VERIFIED:
            continue
        if seen[1] != recorded["size"]:
            return EntryProblem(f"{file} has {seen[1]} bytes, {recorded['size']} when built (truncated or replaced)")
        if file_hash(file) != recorded["blake2b"]:
            return EntryProblem(f"{file} differs from its content when built (same size, other bytes: changed or "
                                "damaged)")
        _VERIFIED.add(seen)
    return None


def rebuild_command(path: Path) -> str:
    """The ``datasets build`` command that rebuilds the entry at ``path`` (from its meta.json)."""
    path = Path(path)
    try:
        meta = _read_meta(path)
        plugin = _registry().get("datasets", meta["dataset"])
    except (BenchError, KeyError):
        return f"delete {path} and build it again with 'python -m bench datasets build NAME'"
    stored = meta.get("params", {})
    preset = stored.get("preset")  # given as --imaging: the command line's default preset is not the plug-in's
    base = {"preset": preset} if preset is not None else {}

    def changes(profile: str) -> dict[str, Any]:
        defaults = params_dict(plugin.make_params(profile, base))
        return {k: v for k, v in stored.items() if k in defaults and defaults[k] != v}

    profile = min(PROFILES, key=lambda p: len(changes(p)))
    words = ["python", "-m", "bench", "datasets", "build", meta["dataset"], "--profile", profile, "--out",
             str(path.parent)] + (["--imaging", preset] if preset is not None else [])
    for key, value in changes(profile).items():
        text = ",".join(map(str, value)) if isinstance(value, list) else str(value)
        words += ["--set", f"{key}={text}"]
    if meta.get("calibration_file"):
        words += ["--calibration", meta["calibration_file"]]
    return " ".join(shlex.quote(w) for w in words)


def verify_entry(path: Path) -> None:
    """Raise :class:`DatasetError` naming the file and the rebuild command unless :func:`check_entry` passes."""
    problem = check_entry(path)
    if problem:
        raise DatasetError(f"{problem}; rebuild it with: {rebuild_command(path)}")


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
    stack = read_tiff(file, "the view stack", "rebuild the dataset")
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
                "intensity_scale", "intensity_unit", "blur_sigma_px", "synthesis_version", "code_version", "psf")


def load_problem(path: Path, *, views: tuple[int, ...] | None = None, binning: int = 1) -> Problem:
    """The entry at ``path`` as a :class:`Problem`: the selected views, binned, in µm (line integrals); no truth.

    The entry is verified first (:func:`verify_entry`, once per process and file)."""
    path = Path(path)
    verify_entry(path)
    meta = _read_meta(path)
    geometry = FIMicGeometry.from_csv(path / "calibration.csv")
    stored = geometry.view_numbers
    if list(stored) != list(meta.get("views", [])):
        raise DatasetError(f"{path}: calibration.csv uses views {list(stored)} but meta.json lists "
                           f"{meta.get('views')}; rebuild the dataset")
    chosen = geometry.subset(views)
    index = [stored.index(n) for n in chosen.view_numbers]
    shape = (len(stored), geometry.ei_size_px, geometry.ei_size_px)
    stacks = load_tag_images(meta, lambda name: _read_stack(path / name, shape)[index])  # bench/preprocess.py
    images = [FIMicGeometry.bin_image(stack, binning) for stack in stacks]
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
    verify_entry(path)
    meta = _read_meta(path)
    if meta.get("kind") == "recording":  # a real recording: no truth
        return Truth(volumes=None)
    grid = _eval_grid(meta)
    volumes = np.stack([_read_volume(path / f"gt_t{i}.mat", grid.shape) for i in range(len(meta["times_s"]))])
    z_range = meta.get("beamlet_z_range_um")
    return Truth(
        volumes=volumes,
        beamlets=tuple(Beamlet(**b) for b in meta["beamlets"]),
        flow_map=_flow_map(meta),
        z_range_um=tuple(z_range) if z_range is not None else None,
        crossings_um=np.asarray(meta["crossings_um"], dtype=float) if meta.get("crossings_um") else None,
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
    overrides = with_preset(_registry().get("datasets", name), _build_overrides(name, assignments), imaging)
    path = dataset_path(name, root=root, overrides=overrides, profile=profile, calibration=calibration)
    existed = is_complete(path)
    problem = check_entry(path) if existed else None
    path = ensure_dataset(name, root=root, overrides=overrides, profile=profile, progress=progress,
                          calibration=calibration)
    meta = _read_meta(path)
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
    registry = _registry()
    print("dataset plug-ins:")
    for name in registry.names("datasets"):
        print(f"  {name}: {registry.plugins['datasets'][name].description}")
    root = Path(root)
    entries = _entries(root)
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
