"""FIMic geometry: the affine orthographic calibration of the elemental images.

Each elemental image (EI, one *view*) of the Fourier Integral Microscope is an
orthographic projection of the volume (thesis Eq. 2.1)::

    u = k·(x + a_x·z) + b_x,    v = k·(y + a_y·z) + b_y

with world coordinates x, y, z in µm, sensor pixels u (column), v (row), the
object-space sampling k = ``px_per_um`` and b the lens centre on the sensor
in px. Pixel ``i`` covers [i − ½, i + ½): its centre is the integer ``i``.

The default calibration follows thesis Table 2.1 and docs/architecture.md §2: 23 lenses
on a hexagonal lattice (rows 5-4-5-4-5), the central 19 used (rows 3-4-5-4-3),
numbered row-major from the top of the sensor so that view 10 is the centre
(numbering of thesis Table 4.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pandas as pd

from bench.core.errors import CalibrationError

# Thesis Table 2.1 (lengths in mm, pixel pitch in µm).
F_MO_MM = 20.0
F_TL_MM = 200.0
F_RL_MM = 100.0
F_MLA_MM = 6.5
MLA_PITCH_MM = 1.0
PIXEL_PITCH_UM = 2.2
APERTURE_STOP_MM = 11.2

MAGNIFICATION = (F_TL_MM / F_MO_MM) * (F_MLA_MM / F_RL_MM)  # 0.65
OBJECT_PIXEL_UM = PIXEL_PITCH_UM / MAGNIFICATION  # 3.385 µm
SENSOR_SHAPE_PX = (2048, 2400)  # (H, W); see docs/geometry.md for why not 1800 × 2400
EI_SIZE_PX = 454  # floor(lens pitch / pixel pitch) = floor(454.5)

CSV_COLUMNS = ("view", "used", "a_x", "a_y", "b_x", "b_y", "px_per_um")


@dataclass(frozen=True)
class View:
    """One elemental image: tilt ``a`` (dimensionless) and lens centre ``b`` (px)."""

    number: int
    used: bool
    a_x: float
    a_y: float
    b_x: float
    b_y: float

    @property
    def tilt_deg(self) -> float:
        """Angle between the view direction and the optical axis, degrees."""
        return math.degrees(math.atan(math.hypot(self.a_x, self.a_y)))

    @property
    def direction(self) -> np.ndarray:
        """Unit vector along which this view integrates (x, y, z)."""
        d = np.array([-self.a_x, -self.a_y, 1.0])
        return d / np.linalg.norm(d)


def _default_lenses() -> list[tuple[float, float, bool]]:
    """MLA lens centres (mm), row-major from the top, used lenses first.

    Rows j = −2..2 at y = j·(√3/2)·p; even rows hold x ∈ {−2..2}·p, odd rows
    x ∈ {±0.5, ±1.5}·p. The x = ±2p lenses of rows ±2 are vignetted (unused).
    """
    used, unused = [], []
    for j in range(-2, 3):
        xs = [-2.0, -1.0, 0.0, 1.0, 2.0] if j % 2 == 0 else [-1.5, -0.5, 0.5, 1.5]
        for i in xs:
            lens = (i * MLA_PITCH_MM, j * math.sqrt(3) / 2 * MLA_PITCH_MM)
            (unused if abs(j) == 2 and abs(i) == 2 else used).append(lens)
    return [(x, y, True) for x, y in used] + [(x, y, False) for x, y in unused]


@dataclass(frozen=True)
class FIMicGeometry:
    """Calibrated FIMic: all lenses, the sensor and the current pixel binning.

    ``views`` holds every lens (used or not); ``selected`` the view numbers a
    reconstruction uses (default: all used views). ``binning`` > 1 describes
    sensor images summed over ``binning × binning`` pixel blocks.
    """

    views: tuple[View, ...]
    px_per_um: float
    sensor_shape: tuple[int, int] = SENSOR_SHAPE_PX
    ei_size_px: int = EI_SIZE_PX
    binning: int = 1
    selected: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        numbers = [v.number for v in self.views]
        if len(set(numbers)) != len(numbers):
            dup = sorted({n for n in numbers if numbers.count(n) > 1})
            raise CalibrationError(f"duplicate view numbers {dup}: give every lens its own number")
        if not any(v.used for v in self.views):
            raise CalibrationError("no view is marked used: set used=true for at least one lens")
        values = [self.px_per_um] + [c for v in self.views for c in (v.a_x, v.a_y, v.b_x, v.b_y)]
        if not all(math.isfinite(c) for c in values) or self.px_per_um <= 0:
            raise CalibrationError("calibration holds NaN, infinite or non-positive values: fix the table")
        if self.selected is not None:
            used = {v.number for v in self.views if v.used}
            bad = [n for n in self.selected if n not in used]
            if bad or not self.selected:
                raise CalibrationError(
                    f"view subset {list(self.selected)} is empty or names views that are not used "
                    f"lenses ({bad}); choose from {sorted(used)}"
                )
            repeated = sorted({n for n in self.selected if self.selected.count(n) > 1})
            if repeated:
                raise CalibrationError(f"view subset {list(self.selected)} names view(s) {repeated} more than "
                                       "once; give each view once")
        if self.binning == 1:
            self._check_on_sensor()

    def _check_on_sensor(self) -> None:
        """Every used lens's centre lies on the sensor (:meth:`crop` checks that its whole EI does)."""
        h, w = self.sensor_shape
        for v in self.views:
            if v.used and not (0 <= v.b_x <= w - 1 and 0 <= v.b_y <= h - 1):
                raise CalibrationError(
                    f"view {v.number}: lens centre (b_x, b_y) = ({v.b_x:.1f}, {v.b_y:.1f}) px lies outside the "
                    f"{w} × {h} px sensor; fix b_x, b_y (px on the sensor) in the calibration, or mark the lens "
                    "used=false"
                )

    # ----------------------------------------------------------------- build
    @classmethod
    def default(cls) -> "FIMicGeometry":
        """The calibration derived from thesis Table 2.1 (docs/architecture.md §2)."""
        k = 1.0 / OBJECT_PIXEL_UM
        h, w = SENSOR_SHAPE_PX
        views = []
        for n, (x_mm, y_mm, used) in enumerate(_default_lenses(), start=1):
            # The relay images the BFP onto the MLA at f_RL/f_TL = 0.5: the lens
            # at ρ samples the BFP at 2ρ; Abbe sine condition ρ' = 2ρ / f_MO.
            rx, ry = 2 * x_mm / F_MO_MM, 2 * y_mm / F_MO_MM
            dz = math.sqrt(1.0 - rx * rx - ry * ry)
            views.append(
                View(
                    number=n,
                    used=used,
                    a_x=rx / dz,
                    a_y=ry / dz,
                    b_x=(w - 1) / 2 + x_mm * 1000 / PIXEL_PITCH_UM,
                    b_y=(h - 1) / 2 + y_mm * 1000 / PIXEL_PITCH_UM,
                )
            )
        return cls(views=tuple(views), px_per_um=k)

    def subset(self, numbers: Iterable[int] | None) -> "FIMicGeometry":
        """This geometry restricted to the given view numbers (None: all used)."""
        return replace(self, selected=None if numbers is None else tuple(int(n) for n in numbers))

    def binned(self, factor: int) -> "FIMicGeometry":
        """Geometry of images summed over ``factor × factor`` pixel blocks.

        A binned pixel i covers original pixels f·i … f·i + f − 1, whose centre
        is f·i + (f − 1)/2, so u' = (u − (f − 1)/2) / f.
        """
        if factor not in (1, 2, 4, 8):
            raise CalibrationError(f"binning must be 1, 2, 4 or 8, not {factor}")
        if factor == 1:
            return self
        shift = (factor - 1) / 2
        views = tuple(
            replace(v, b_x=(v.b_x - shift) / factor, b_y=(v.b_y - shift) / factor) for v in self.views
        )
        h, w = self.sensor_shape
        return replace(
            self,
            views=views,
            px_per_um=self.px_per_um / factor,
            sensor_shape=(h // factor, w // factor),
            ei_size_px=self.ei_size_px // factor,
            binning=self.binning * factor,
        )

    # ----------------------------------------------------------------- query
    @property
    def um_per_px(self) -> float:
        """Object-space size of one (binned) pixel, µm."""
        return 1.0 / self.px_per_um

    @property
    def used_views(self) -> tuple[View, ...]:
        """The views a reconstruction uses: the selected subset, or all used lenses."""
        if self.selected is not None:
            by_number = {v.number: v for v in self.views}
            return tuple(by_number[n] for n in self.selected)
        return tuple(v for v in self.views if v.used)

    @property
    def view_numbers(self) -> tuple[int, ...]:
        return tuple(v.number for v in self.used_views)

    @property
    def central_view(self) -> int:
        """The number of the used view closest to the optical axis (smallest tilt; view 10 of all 19)."""
        return min(self.used_views, key=lambda v: (v.tilt_deg, v.number)).number

    def view(self, number: int) -> View:
        for v in self.views:
            if v.number == number:
                return v
        raise CalibrationError(f"no view {number}; views are {[v.number for v in self.views]}")

    def project(self, points_um: np.ndarray, view: View) -> tuple[np.ndarray, np.ndarray]:
        """Full-sensor pixel coordinates (u, v) of world points (N, 3) in µm."""
        p = np.asarray(points_um, dtype=np.float64)
        k = self.px_per_um
        u = k * (p[..., 0] + view.a_x * p[..., 2]) + view.b_x
        v = k * (p[..., 1] + view.a_y * p[..., 2]) + view.b_y
        return u, v

    def ei_origin(self, view: View) -> tuple[float, float]:
        """Sensor coordinates (column, row) of the top-left pixel of the view's EI.

        The crop is cut at full resolution (integer origin o) and then binned,
        so in binned pixels the origin is o / binning (see :meth:`binned`).
        """
        f = self.binning
        half = EI_SIZE_PX / 2
        shift = (f - 1) / 2
        ou = math.floor(view.b_x * f + shift - half + 0.5)
        ov = math.floor(view.b_y * f + shift - half + 0.5)
        return ou / f, ov / f

    def project_ei(self, points_um: np.ndarray, view: View) -> tuple[np.ndarray, np.ndarray]:
        """EI-local pixel coordinates (u, v) of world points (N, 3) in µm."""
        u, v = self.project(points_um, view)
        ou, ov = self.ei_origin(view)
        return u - ou, v - ov

    def crop(self, sensor_image: np.ndarray, view: View) -> np.ndarray:
        """The elemental image of ``view`` cut from a full-resolution sensor image."""
        if self.binning != 1:
            raise CalibrationError("crop full-resolution sensor images, then bin the EIs (bin_image)")
        if sensor_image.shape[-2:] != self.sensor_shape:
            raise CalibrationError(
                f"sensor image is {sensor_image.shape[-2:]} px but the geometry expects "
                f"{self.sensor_shape} (H, W)"
            )
        ou, ov = (int(c) for c in self.ei_origin(view))
        n = self.ei_size_px
        h, w = self.sensor_shape
        if not (0 <= ou <= w - n and 0 <= ov <= h - n):
            raise CalibrationError(
                f"view {view.number}: its {n}-px elemental image at column {ou}, row {ov} extends past the "
                f"{w} × {h} px sensor; move its lens centre (b_x, b_y) = ({view.b_x:.1f}, {view.b_y:.1f}) px inward"
            )
        return sensor_image[..., ov : ov + n, ou : ou + n]

    def ray(self, view: View, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Orthographic ray of full-sensor pixel (u, v): x(z) = x0 − a_x·z, y(z) = y0 − a_y·z.

        Returns ``origin`` (..., 3), the point of the ray at z = 0 in µm, and the
        unit ``direction`` (3,) shared by every ray of the view.
        """
        k = self.px_per_um
        x0 = (np.asarray(u, dtype=np.float64) - view.b_x) / k
        y0 = (np.asarray(v, dtype=np.float64) - view.b_y) / k
        origin = np.stack([x0, y0, np.zeros_like(x0)], axis=-1)
        return origin, view.direction

    @staticmethod
    def bin_image(image: np.ndarray, factor: int) -> np.ndarray:
        """Sum ``factor × factor`` pixel blocks of the last two axes (drops a ragged edge)."""
        if factor == 1:
            return image
        h, w = image.shape[-2] // factor, image.shape[-1] // factor
        trimmed = image[..., : h * factor, : w * factor]
        shape = trimmed.shape[:-2] + (h, factor, w, factor)
        return trimmed.reshape(shape).sum(axis=(-3, -1))

    # ----------------------------------------------------------------- table
    def table(self) -> pd.DataFrame:
        """One row per lens: view, used, tilt angles (deg), a_x, a_y, b_x, b_y (px)."""
        rows = [
            {
                "view": v.number,
                "used": v.used,
                "tilt_x_deg": math.degrees(math.atan(v.a_x)),
                "tilt_y_deg": math.degrees(math.atan(v.a_y)),
                "tilt_deg": v.tilt_deg,
                "a_x": v.a_x,
                "a_y": v.a_y,
                "b_x": v.b_x,
                "b_y": v.b_y,
            }
            for v in self.views
        ]
        return pd.DataFrame(rows)

    def to_csv(self, path: str | Path) -> None:
        """Write the calibration CSV (columns ``view,used,a_x,a_y,b_x,b_y,px_per_um``)."""
        df = pd.DataFrame(
            [
                {"view": v.number, "used": v.used, "a_x": v.a_x, "a_y": v.a_y,
                 "b_x": v.b_x, "b_y": v.b_y, "px_per_um": self.px_per_um}
                for v in self.views
            ],
            columns=list(CSV_COLUMNS),
        )
        df.to_csv(path, index=False, float_format="%.17g")

    @classmethod
    def from_csv(cls, path: str | Path, **kwargs) -> "FIMicGeometry":
        """Read and validate a calibration CSV; raise :class:`CalibrationError` when malformed."""
        path = Path(path)
        try:
            df = pd.read_csv(path)
        except FileNotFoundError:
            raise CalibrationError(f"calibration file {path} does not exist") from None
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
            raise CalibrationError(f"calibration file {path} is not a readable CSV ({exc})") from None
        missing = [c for c in CSV_COLUMNS if c not in df.columns]
        if missing:
            raise CalibrationError(
                f"calibration file {path} lacks column(s) {missing}; expected {','.join(CSV_COLUMNS)}"
            )
        if df.empty:
            raise CalibrationError(f"calibration file {path} has no rows")
        numeric = df[["a_x", "a_y", "b_x", "b_y", "px_per_um"]].apply(pd.to_numeric, errors="coerce")
        if not np.isfinite(numeric.to_numpy(dtype=float)).all():
            bad = df["view"][~np.isfinite(numeric.to_numpy(dtype=float)).all(axis=1)].tolist()
            raise CalibrationError(f"calibration file {path}: NaN or non-numeric values for view(s) {bad}")
        if numeric["px_per_um"].nunique() != 1:
            raise CalibrationError(f"calibration file {path}: px_per_um differs between rows; use one value")
        used = df["used"].astype(str).str.strip().str.lower()
        if not used.isin(["true", "false", "1", "0"]).all():
            raise CalibrationError(f"calibration file {path}: column 'used' must be true/false")
        if df["view"].duplicated().any():
            dup = sorted(df["view"][df["view"].duplicated()].unique().tolist())
            raise CalibrationError(f"calibration file {path}: duplicate view number(s) {dup}")
        views = tuple(
            View(int(row.view), u in ("true", "1"), float(ax), float(ay), float(bx), float(by))
            for row, u, ax, ay, bx, by in zip(
                df.itertuples(), used, numeric["a_x"], numeric["a_y"], numeric["b_x"], numeric["b_y"]
            )
        )
        try:
            return cls(views=views, px_per_um=float(numeric["px_per_um"].iloc[0]), **kwargs)
        except CalibrationError as exc:
            raise CalibrationError(f"calibration file {path}: {exc}") from None


def parse_views(text: str | Sequence[int] | None) -> tuple[int, ...] | None:
    """Parse a view list such as ``"1-6,9,10,11,13-19"`` (thesis Table 4.2 notation); each view at most once."""
    if text is None or (isinstance(text, str) and text.strip().lower() in ("", "all")):
        return None
    numbers: list[int] = []
    if not isinstance(text, str):
        numbers = [int(n) for n in text]
    else:
        for part in text.replace(" ", "").split(","):
            try:
                if "-" in part:
                    lo, hi = (int(p) for p in part.split("-"))
                    numbers.extend(range(lo, hi + 1))
                else:
                    numbers.append(int(part))
            except ValueError:
                raise CalibrationError(f"cannot read view list {text!r}: write e.g. '9,10,11' or '1-6,9'") from None
    repeated = sorted({n for n in numbers if numbers.count(n) > 1})
    if repeated:
        raise CalibrationError(f"view list {text!r} names view(s) {repeated} more than once; give each view once")
    return tuple(numbers)
