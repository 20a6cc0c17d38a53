"""Real FIMic recordings as dataset entries: frames and a calibration in, an entry without truth out.

:func:`import_recording` checks the inputs (every frame matches the
calibration's sensor or its EI stack, the instants agree with ``dt_s``,
the calibration validates), cuts the elemental images with the
calibration and writes an entry like a synthetic one (``views_t{i}.tif``,
``sensor_t{i}.tif``, ``calibration.csv``, ``meta.json`` with
``kind = "recording"``) but without ``gt_t{i}.mat``: methods run on it as
on any dataset, metrics that need the truth have none. Counts are read
back through :mod:`bench.store.preprocess` with the camera's dark offset and
the contrast given here. The entry is written into a temporary folder in
``root`` and renamed when complete, so nothing half-written is left.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import tifffile

from bench.core.errors import CalibrationError, DatasetError, ParameterError
from bench.core.files import file_hash, read_tiff, writable_dir
from bench.core.geometry import FIMicGeometry
from bench.core.memory import check_grid_memory
from bench.core.optics import FIMicOptics
from bench.core.plugins import PROFILES, Dataset
from bench.core.progress import note
from bench.store.preprocess import BACKGROUNDS
from bench.core.problem import DEFAULT_BOUNDS_UM
from bench.simulation.render_exact import paste

KIND = "recording"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.]*$")
_KEY_DIGITS = 12  # hex digits of the inputs key in an entry's folder name
SATURATED_WARNING = 0.01  # fraction of saturated pixels in a frame's used views above which import warns


@dataclass(frozen=True)
class RecordingParams:
    entry: str = ""
    """The entry's folder name under the data root (``<name>-<inputs key>``), found by :func:`find_recording`."""


class RecordedDataset(Dataset):
    """An imported recording in a run (``--datasets NAME``): its entry is found under the data root, never built."""

    description = "a recording imported with 'python -m bench datasets import' (no ground truth)"
    Params = RecordingParams

    def build(self, params: RecordingParams, out_dir: Path, *, progress: bool = True) -> None:
        raise DatasetError(f"{self.name} is an imported recording, not a synthetic dataset: import it again with "
                           f"'python -m bench datasets import {self.name} --images ... --calibration ...'")


def _is_recording(folder: Path) -> bool:
    try:
        return json.loads((folder / "meta.json").read_text(encoding="utf-8")).get("kind") == KIND
    except (OSError, ValueError):
        return False


def find_recording(name: str, root: Path) -> Path | None:
    """The entry of the recording imported as ``name`` under ``root`` (``name`` may also be the entry's folder
    name); None when there is none. Several imports under one name are a :class:`DatasetError` naming them."""
    root = Path(root)
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name) or not root.is_dir():
        return None
    if _is_recording(root / name):
        return root / name
    pattern = re.compile(rf"{re.escape(name)}-[0-9a-f]{{{_KEY_DIGITS}}}")
    found = sorted(p for p in root.iterdir() if pattern.fullmatch(p.name) and _is_recording(p))
    if len(found) > 1:
        raise DatasetError(f"{len(found)} recordings are imported as {name!r} in {root} "
                           f"({', '.join(p.name for p in found)}); name one by its folder, e.g. --datasets "
                           f"{found[-1].name}")
    return found[0] if found else None


def recordings(root: Path) -> list[str]:
    """Names of the recordings imported under ``root`` (for error messages and listings)."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted({p.name[:-_KEY_DIGITS - 1] for p in root.iterdir() if _is_recording(p)})


def recording_plugin(name: str, root: Path) -> type[RecordedDataset] | None:
    """A dataset plug-in class named ``name`` for the recording imported under ``root`` (None: no such import)."""
    folder = find_recording(name, root)
    if folder is None:
        return None
    entry = {"entry": folder.name}
    return type(f"Recording_{name}", (RecordedDataset,),
                {"name": name, "profiles": {profile: entry for profile in PROFILES}, "__module__": __name__})


def _read_frame(file: Path, geometry: FIMicGeometry, what: str) -> tuple[np.ndarray, np.ndarray]:
    """(sensor (H, W), EI stack (views, n, n)) uint16 of a full-sensor frame or a stack of the used views."""
    frame = read_tiff(file, what, "give the path of a 16-bit TIFF")
    if frame.dtype not in (np.uint8, np.uint16):
        raise DatasetError(f"{what} {file} holds {frame.dtype} values; give the camera's 8- or 16-bit counts")
    n = geometry.ei_size_px
    stack_shape = (len(geometry.used_views), n, n)
    full_scale = np.iinfo(frame.dtype).max
    if frame.shape == tuple(geometry.sensor_shape):
        sensor = frame.astype(np.uint16)
        stack = np.stack([geometry.crop(sensor, v) for v in geometry.used_views])
        _check_exposure(stack, full_scale, f"{what} {file}")
        return sensor, stack
    if frame.shape == stack_shape:
        stack = frame.astype(np.uint16)
        _check_exposure(stack, full_scale, f"{what} {file}")
        return np.clip(np.rint(paste(stack, geometry)), 0, 65535).astype(np.uint16), stack
    h, w = geometry.sensor_shape
    raise DatasetError(f"{what} {file} is {frame.shape} px but the calibration expects a {w} × {h} (W × H) sensor "
                       f"frame or a stack {stack_shape} of its used views; give frames of the calibrated camera "
                       f"or its calibration")


def _check_exposure(views: np.ndarray, full_scale: int, what: str) -> None:
    """A :class:`DatasetError` when the used views of a frame are uniform (all zero, all saturated: no image);
    a warning naming the frame when more than :data:`SATURATED_WARNING` of their pixels are saturated."""
    low, high = int(views.min()), int(views.max())
    if low == high:
        state = "all zero" if high == 0 else "saturated" if high == full_scale else f"uniform ({high} counts)"
        raise DatasetError(f"{what}: every pixel of the used views is {state}, so it holds no image; give the "
                           f"frame of the tagged beamlets (check the exposure and the file)")
    saturated = float(np.mean(views == full_scale))
    if saturated > SATURATED_WARNING:
        note(f"warning: {what}: {100 * saturated:.1f} % of the used views' pixels are saturated ({full_scale} "
             f"counts); intensities there are clipped")


def _instants(n_frames: int, dt_s: float | None, times_s: Sequence[float] | None) -> list[float]:
    """The instants (s) of ``n_frames`` frames from ``dt_s`` and/or ``times_s``, checked to agree."""
    if dt_s is not None and not (math.isfinite(dt_s) and dt_s > 0):
        raise ParameterError(f"--dt must be a finite time > 0 s between frames, not {dt_s}")
    if times_s is not None:
        times = [float(t) for t in times_s]
        if len(times) != n_frames:
            raise ParameterError(f"{len(times)} instants for {n_frames} frames; give one time per frame")
        if not all(map(math.isfinite, times)):
            raise ParameterError(f"--times {times}: instants must be finite times in s (no nan or inf)")
        if times[0] != 0.0 or any(b <= a for a, b in zip(times, times[1:])):
            raise ParameterError(f"instants {times} must start at 0 s and increase strictly")
        if dt_s is not None and not np.allclose(np.diff(times), dt_s, rtol=1e-9, atol=0.0):
            raise ParameterError(f"the instants {times} s are not {dt_s:g} s apart; drop --dt or fix the times")
        return times
    if dt_s is None:
        if n_frames > 1:
            raise ParameterError(f"{n_frames} frames need the time between them: give --dt SECONDS")
        return [0.0]
    return [i * dt_s for i in range(n_frames)]


def _inputs_key(name: str, files: list[Path], settings: dict[str, Any]) -> str:
    text = json.dumps({"name": name, "files": [file_hash(f) for f in files], "settings": settings}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:_KEY_DIGITS]


def import_recording(
    name: str,
    images: Sequence[Path],
    calibration: Path,
    *,
    root: Path,
    dt_s: float | None = None,
    times_s: Sequence[float] | None = None,
    reference: Path | None = None,
    contrast: str = "bright",
    dark_offset_counts: float = 0.0,
    background: str | None = None,
    optics: str = "fimic",
    grid: int = 256,
    description: str = "",
) -> Path:
    """Write a recording's entry ``<root>/<name>-<key>`` (or reuse it) and return its folder.

    ``images`` are one 16-bit TIFF per instant (full sensor frames or EI
    stacks of the calibration's used views), ``dt_s`` the time between them
    (or ``times_s`` the instants); ``reference`` an untagged frame (the
    background of bleached tags); ``background`` the preprocessing's
    background (:data:`bench.store.preprocess.BACKGROUNDS`; default: the reference
    if given, else a per-view fit); ``optics = "fimic"`` records the PSF
    model of thesis Table 2.1 for PSF-aware methods, ``"none"`` none.
    """
    if not _NAME.match(name):
        raise ParameterError(f"recording name {name!r}: use letters, digits, '_' and '.', starting with a letter "
                             f"or digit")
    from bench.core.registry import PROBLEM, default_registry

    registry = default_registry()
    taken = {"datasets": "a synthetic dataset", "methods": "a method", "metrics": "a metric"}
    owner = next((what for kind, what in taken.items() if name in registry.plugins[kind]),
                 "the runner's settings (--set problem.binning=2)" if name == PROBLEM else None)
    if owner is not None:
        raise ParameterError(f"recording name {name!r} is the name of {owner}, so '--set {name}.KEY=VALUE' would "
                             f"be ambiguous; choose another")
    if not images:
        raise ParameterError("give at least one frame (--images t0.tif [t1.tif ...])")
    if contrast not in ("bright", "bleached"):
        raise ParameterError(f"contrast must be bright or bleached, not {contrast!r}")
    background = background or ("reference" if reference is not None else "fit")
    if background not in BACKGROUNDS or (background == "reference") != (reference is not None):
        raise ParameterError(f"background {background!r} needs {'a' if background == 'reference' else 'no'} "
                             f"--reference; choose one of {', '.join(BACKGROUNDS)}")
    if optics not in ("fimic", "none"):
        raise ParameterError(f"optics must be fimic or none, not {optics!r}")
    if not (math.isfinite(dark_offset_counts) and dark_offset_counts >= 0):
        raise ParameterError(f"the dark offset must be a finite number ≥ 0 counts, not {dark_offset_counts}")
    if grid < 4:
        raise ParameterError(f"grid must be ≥ 4 voxels per axis, not {grid}")
    times = _instants(len(images), dt_s, times_s)
    check_grid_memory(grid, len(times), f"recording {name!r}, --grid {grid}")
    try:
        geometry = FIMicGeometry.from_csv(calibration)
    except CalibrationError as exc:
        raise DatasetError(f"{exc}; fix the calibration table (columns view,used,a_x,a_y,b_x,b_y,px_per_um)") \
            from None
    frames = [_read_frame(Path(f), geometry, f"frame t{i}") for i, f in enumerate(images)]
    ref = _read_frame(Path(reference), geometry, "reference") if reference is not None else None
    settings = {"times_s": times, "contrast": contrast, "dark_offset_counts": dark_offset_counts,
                "background": background, "optics": optics, "grid": grid}
    inputs = [Path(calibration), *map(Path, images), *([Path(reference)] if reference is not None else [])]
    root = writable_dir(Path(root), "dataset folder", "choose a writable folder with --out DIR")
    final = root / f"{name}-{_inputs_key(name, inputs, settings)}"
    from bench.store.entries import announce, build_folder, check_entry, publish, remove_stale_builds

    damaged = check_entry(final) if (final / "meta.json").is_file() else None
    if (final / "meta.json").is_file() and damaged is None:
        return final
    if damaged is not None:
        announce(f"importing {final} again: {damaged}")
    remove_stale_builds(root)
    with build_folder(root, final) as work:
        _write(work, name, description, geometry, frames, ref, settings, [str(Path(f).resolve()) for f in inputs])
        # a damaged entry is replaced; a whole one imported meanwhile by another process is kept
        publish(work, final, replace=damaged is not None)
    return final



def _write(folder: Path, name: str, description: str, geometry: FIMicGeometry,
           frames: list[tuple[np.ndarray, np.ndarray]], reference: tuple[np.ndarray, np.ndarray] | None,
           settings: dict[str, Any], sources: list[str]) -> None:
    """The entry's files and meta.json in ``folder``."""
    from bench.store.entries import SYNTHESIS_VERSION, code_version, seal

    files = ["calibration.csv"]
    geometry.to_csv(folder / "calibration.csv")
    for i, (sensor, views) in enumerate(frames):
        tifffile.imwrite(folder / f"sensor_t{i}.tif", sensor)
        tifffile.imwrite(folder / f"views_t{i}.tif", views)
        files += [f"sensor_t{i}.tif", f"views_t{i}.tif"]
    if reference is not None:
        tifffile.imwrite(folder / "reference_views.tif", reference[1])
        files.append("reference_views.tif")
    grid = settings["grid"]
    meta = {
        "dataset": name,
        "description": description or f"recording {name} ({len(frames)} instants)",
        "kind": KIND,
        "synthesis_version": SYNTHESIS_VERSION,
        "times_s": settings["times_s"],
        "views": list(geometry.view_numbers),
        "sensor_shape": list(geometry.sensor_shape),
        "ei_size_px": geometry.ei_size_px,
        "eval_grid": {"shape": [grid] * 3, "bounds_um": [list(b) for b in DEFAULT_BOUNDS_UM]},
        "contrast": settings["contrast"],
        "camera": {"model": "recorded", "dark_offset_counts": settings["dark_offset_counts"]},
        "intensity_scale": 1.0,
        "intensity_unit": "counts above the dark offset (bright tags); relative dip below the background (bleached)",
        "bleached_scale_um": 1.0,
        "preprocess": {"background": settings["background"]},
        "reference": "reference_views.tif" if reference is not None else None,
        "psf": FIMicOptics().to_meta() if settings["optics"] == "fimic" else {"model": "none"},
        "blur_sigma_px": 0.0,
        "beamlets": [],
        "sources": sources,
        "code_version": code_version(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "files": sorted(files),
    }
    (folder / "meta.json").write_text(json.dumps(meta, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    seal(folder, None, "")


def add_import_parser(datasets_subparsers: Any, default_root: Path) -> None:
    """The ``datasets import`` subcommand (wired by :mod:`bench.cli`)."""
    p = datasets_subparsers.add_parser("import", help="import a real recording (frames + calibration, no truth)")
    p.add_argument("name", help="entry name, e.g. jet")
    p.add_argument("--images", nargs="+", type=Path, required=True, help="one 16-bit TIFF per instant")
    p.add_argument("--calibration", type=Path, required=True, help="calibration CSV of the camera")
    p.add_argument("--dt", type=float, default=None, help="time between frames, s")
    p.add_argument("--times", default=None, help="instants, s, comma-separated (instead of or besides --dt)")
    p.add_argument("--reference", type=Path, default=None, help="untagged frame (bleached background)")
    p.add_argument("--contrast", choices=("bright", "bleached"), default="bright")
    p.add_argument("--dark-offset", type=float, default=0.0, help="camera dark offset, counts")
    p.add_argument("--background", choices=BACKGROUNDS, default=None, help="background of the preprocessing")
    p.add_argument("--optics", choices=("fimic", "none"), default="fimic", help="PSF model handed to the methods")
    p.add_argument("--grid", type=int, default=256,
                   help="eval grid voxels per axis over the 1536 × 1536 × 1800 µm box (default 256, 6 µm; 64 for a "
                        "quick look: every method runs 5-10× faster)")
    p.add_argument("--out", type=Path, default=default_root, help=f"dataset cache folder (default {default_root})")


def cli_import(args: argparse.Namespace) -> int:
    """``python -m bench datasets import NAME --images ... --calibration CSV [--dt S] ...``."""
    try:
        times = [float(t) for t in args.times.split(",")] if args.times else None
    except ValueError:
        raise ParameterError(f"--times takes seconds separated by commas, not {args.times!r}") from None
    path = import_recording(args.name, args.images, args.calibration, root=args.out, dt_s=args.dt, times_s=times,
                            reference=args.reference, contrast=args.contrast, dark_offset_counts=args.dark_offset,
                            background=args.background, optics=args.optics, grid=args.grid)
    print(f"imported {path}")
    return 0
