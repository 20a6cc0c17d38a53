"""Loading a verified entry: the :class:`Problem` a method gets and the :class:`Truth` only the engine sees.

Images are divided by the entry's ``intensity_scale``, so loaded images are
line integrals in µm whatever the 16-bit scaling; views are selected and
binned here (:func:`load_problem`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np
import scipy.io

from bench.core.errors import DatasetError
from bench.core.files import read_tiff
from bench.core.geometry import FIMicGeometry
from bench.core.params import make_params
from bench.core.problem import Beamlet, EvalGrid, Problem
from bench.core.truth import Truth
from bench.simulation.flows import advect
from bench.store.entries import dataset_registry, read_meta, verify_entry
from bench.store.preprocess import load_tag_images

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
    meta = read_meta(path)
    geometry = FIMicGeometry.from_csv(path / "calibration.csv")
    stored = geometry.view_numbers
    if list(stored) != list(meta.get("views", [])):
        raise DatasetError(f"{path}: calibration.csv uses views {list(stored)} but meta.json lists "
                           f"{meta.get('views')}; rebuild the dataset")
    chosen = geometry.subset(views)
    index = [stored.index(n) for n in chosen.view_numbers]
    shape = (len(stored), geometry.ei_size_px, geometry.ei_size_px)
    stacks = load_tag_images(meta, lambda name: _read_stack(path / name, shape)[index])  # bench/store/preprocess.py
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
    meta = read_meta(path)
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
    plugin = dataset_registry().plugins["datasets"].get(meta["dataset"])
    if plugin is None or not hasattr(plugin, "case"):
        return None
    case = plugin().case(make_params(plugin.Params, meta["params"], owner=meta["dataset"]))
    times = [float(t) for t in meta["times_s"]]

    def carry(points_um: np.ndarray, i: int, j: int) -> np.ndarray:
        return advect(case.flow, points_um, times[i], times[j], max_step_s=case.max_step_s)

    return carry
