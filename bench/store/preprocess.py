"""Shared preprocessing: recorded counts to the tag images every method reconstructs.

Every method gets the same images (docs/imaging.md); none sees the clean
rendering. Per elemental image, from the counts c of a frame:

* ``bright`` tags: I = c − offset, less the view's background B (``fit``:
  a sigma-clipped quadratic surface through the pixels that are not tags;
  ``none``: no background), over ``intensity_scale`` (counts per µm of
  line integral): T = (I − B)/intensity_scale.
* ``bleached`` tags (dark on the dye's fluorescence): the tags are the
  relative dip below the untagged background B, T = (B − I)/B ×
  ``bleached_scale_um`` (µm of tag line integral per unit dip; 1 for a
  recording of unknown dye depth). B is the ``reference`` frame (the same
  EIs without tags, averaged over several exposures), pixel by pixel, or
  without one the ``fit`` of the frame itself. Dividing by B is the flat
  field: illumination and per-view transmission cancel.

Negative values (noise below the background) are set to 0: MART and RLD
need non-negative data. A dataset without a ``camera`` entry (written
before the camera model) is counts/intensity_scale.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
from scipy.stats import median_abs_deviation

from bench.core.errors import DatasetError

FIT_DEGREE = 2  # polynomial degree of the per-view background surface
FIT_CLIP = 2.5  # robust σ beyond which a pixel on the tags' side is rejected
FIT_ITERATIONS = 6
FIT_STRIDE = 2  # fit on every 2nd pixel in each direction
BACKGROUNDS = ("fit", "reference", "none")


def _design(shape: tuple[int, int], stride: int) -> np.ndarray:
    """Monomials xⁱyʲ (i + j ≤ FIT_DEGREE) of pixel coordinates scaled to [−1, 1], (n_pixels, n_terms)."""
    h, w = shape
    y, x = np.meshgrid(np.linspace(-1, 1, h)[::stride], np.linspace(-1, 1, w)[::stride], indexing="ij")
    terms = [x**i * y**j for i in range(FIT_DEGREE + 1) for j in range(FIT_DEGREE + 1 - i)]
    return np.stack([t.ravel() for t in terms], axis=1)


def background_fit(image: np.ndarray, *, dark_tags: bool) -> np.ndarray:
    """The smooth background (h, w) of one view under its tags: a sigma-clipped quadratic surface.

    Pixels further than ``FIT_CLIP`` robust σ (1.4826·MAD of the residual)
    on the tags' side of the surface (below it for dark tags) are dropped
    and the surface refitted, ``FIT_ITERATIONS`` times.
    """
    design = _design(image.shape, FIT_STRIDE)
    values = np.asarray(image, dtype=np.float64)[::FIT_STRIDE, ::FIT_STRIDE].ravel()
    keep = np.ones(len(values), dtype=bool)
    for _ in range(FIT_ITERATIONS):
        coef, *_ = np.linalg.lstsq(design[keep], values[keep], rcond=None)
        residual = values - design @ coef
        spread = median_abs_deviation(residual[keep], scale="normal")
        side = -residual if dark_tags else residual
        keep = side <= FIT_CLIP * spread
    return (_design(image.shape, 1) @ coef).reshape(image.shape)


def tag_images(counts: np.ndarray, meta: dict[str, Any], reference: np.ndarray | None = None) -> np.ndarray:
    """Tag images (views, h, w) float32 of one frame's counts (views, h, w), as meta.json describes them."""
    if "camera" not in meta:
        return counts.astype(np.float32) / np.float32(meta["intensity_scale"])
    contrast = meta.get("contrast", "bright")
    background = meta.get("preprocess", {}).get("background", "fit")
    if background not in BACKGROUNDS:
        raise DatasetError(f"meta.json preprocess background {background!r} is unknown; use one of {BACKGROUNDS}")
    offset = np.float32(meta["camera"]["dark_offset_counts"])
    frame = counts.astype(np.float32) - offset
    if background == "reference":
        if reference is None:
            raise DatasetError("meta.json asks for a reference background but the entry has no reference frame; "
                               "import it with a reference or choose background 'fit'")
        floor = reference.astype(np.float32) - offset
    elif background == "fit":
        floor = np.stack([background_fit(view, dark_tags=contrast == "bleached") for view in frame])
    else:
        floor = np.zeros_like(frame)
    if contrast == "bleached":
        dip = np.divide(floor - frame, floor, out=np.zeros_like(frame), where=floor > 0)
        tags = dip * np.float32(meta.get("bleached_scale_um", 1.0))
    else:
        tags = (frame - floor) / np.float32(meta["intensity_scale"])
    return np.maximum(tags, 0).astype(np.float32)


def load_tag_images(meta: dict[str, Any], read: Callable[[str], np.ndarray]) -> list[np.ndarray]:
    """The tag images of every instant of an entry; ``read(file name)`` gives a stack (views, h, w) of counts.

    This is the hook of :func:`bench.store.datasets.load_problem`: it reads
    ``views_t{i}.tif`` and, when meta.json names one, the reference frame.
    """
    reference = read(meta["reference"]) if meta.get("reference") else None
    return [tag_images(read(f"views_t{i}.tif"), meta, reference) for i in range(len(meta["times_s"]))]
