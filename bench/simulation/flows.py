"""Velocity fields that displace the tagged beamlets, and their RK4 advection.

World coordinates are the measurement box's (x, y, z) in µm, velocities in
µm/s, time in s. Four flows (docs/architecture.md §3, issue 11):

* :class:`PoiseuilleFlow`: u(z) = u_max[1 − (2z/H)²] along x (thesis Eq. 3.4).
* :class:`bench.simulation.channel_turbulence.SyntheticChannelFlow`: a synthetic
  near-wall turbulent channel flow at Re_τ = 5200 standing in for JHTDB
  channel5200 (thesis §3.2.2).
* :class:`StagnationFlow`: Homann's axisymmetric stagnation-point flow
  against a wall (the thesis chapter 5 jet).
* :class:`GriddedFlow`: a user-supplied gridded velocity cutout (e.g. JHTDB).
"""

from __future__ import annotations

import functools
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from numba import njit
from scipy.integrate import solve_bvp
from scipy.interpolate import CubicSpline, RegularGridInterpolator

from bench.core.errors import DatasetError, ParameterError


class Flow(Protocol):
    """A velocity field u(X, t)."""

    def velocity_um_s(self, points_um: np.ndarray, t_s: float) -> np.ndarray:
        """Velocity (N, 3) in µm/s at points (N, 3) in µm and time ``t_s``."""
        ...


def rk4_steps(duration_s: float, max_step_s: float) -> int:
    """Number of equal RK4 steps no longer than ``max_step_s`` covering ``|duration_s|``."""
    if not (math.isfinite(max_step_s) and max_step_s > 0):
        raise ParameterError(f"the RK4 step must be a finite time > 0 s, not {max_step_s}")
    return max(1, math.ceil(abs(duration_s) / max_step_s - 1e-9))


_PARALLEL_MIN_POINTS = 16_384  # per thread: below this a thread costs more than it saves


def advect(flow: Flow, points_um: np.ndarray, t0_s: float, t1_s: float, *, max_step_s: float,
           threads: int = 1) -> np.ndarray:
    """Positions at ``t1_s`` of the particles at ``points_um`` (N, 3) at ``t0_s``.

    Classical fixed-step RK4 with ``rk4_steps(t1 − t0, max_step_s)`` equal
    steps. ``t1_s < t0_s`` integrates backwards: the inverse flow map Φ⁻¹.
    ``threads`` > 1 advects equal parts of the points concurrently (numpy
    releases the GIL); the result does not depend on it.
    """
    p = np.array(points_um, dtype=np.float64, copy=True)
    parts = min(threads, len(p) // _PARALLEL_MIN_POINTS)
    if parts > 1:
        with ThreadPoolExecutor(parts) as pool:
            return np.concatenate(list(pool.map(
                lambda part: advect(flow, part, t0_s, t1_s, max_step_s=max_step_s), np.array_split(p, parts))))
    n = rk4_steps(t1_s - t0_s, max_step_s)
    h = (t1_s - t0_s) / n
    for i in range(n):
        t = t0_s + i * h
        k1 = flow.velocity_um_s(p, t)
        k2 = flow.velocity_um_s(p + 0.5 * h * k1, t + 0.5 * h)
        k3 = flow.velocity_um_s(p + 0.5 * h * k2, t + 0.5 * h)
        k4 = flow.velocity_um_s(p + h * k3, t + h)
        p += (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return p


@njit(cache=True, nogil=True)
def cubic_at(coefficients: np.ndarray, step: float, t: float, col: int) -> tuple[float, float]:
    """Value and derivative at t ≥ 0 of column ``col`` of a :class:`CubicTable` (its coefficients)."""
    n = coefficients.shape[1]
    last = n * step
    i = min(int(t / step), n - 1)
    s = min(t, last) - i * step
    c0, c1, c2, c3 = (coefficients[0, i, col], coefficients[1, i, col], coefficients[2, i, col],
                      coefficients[3, i, col])
    value = ((c0 * s + c1) * s + c2) * s + c3
    derivative = (3.0 * c0 * s + 2.0 * c1) * s + c2
    return value + max(t - last, 0.0) * derivative, derivative


@njit(cache=True, nogil=True)
def _cubic_columns(coefficients: np.ndarray, step: float, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    columns = coefficients.shape[2]
    value, derivative = np.empty((t.size, columns)), np.empty((t.size, columns))
    for p in range(t.size):
        for col in range(columns):
            value[p, col], derivative[p, col] = cubic_at(coefficients, step, t[p], col)
    return value, derivative


@dataclass(frozen=True)
class CubicTable:
    """Functions tabulated on the uniform nodes 0, step, 2·step, …: a not-a-knot cubic spline (C², so a
    velocity built from its derivative is C¹ and RK4 keeps its order), continued linearly beyond the
    last node. ``coefficients`` (4, nodes − 1, columns) are scipy's, highest power first."""

    step: float
    coefficients: np.ndarray

    @classmethod
    def fit(cls, step: float, values: np.ndarray) -> "CubicTable":
        """The spline through ``values`` (nodes, columns) or (nodes,)."""
        values = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
        spline = CubicSpline(step * np.arange(len(values)), values, axis=0)
        return cls(float(step), np.ascontiguousarray(spline.c))

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values and derivatives (N, columns) at t ≥ 0 (N,)."""
        return _cubic_columns(self.coefficients, self.step, np.ascontiguousarray(t, dtype=np.float64))


class PoiseuilleFlow:
    """Plane Poiseuille flow along x between walls at z = z_c ± H/2 (thesis Eq. 3.4).

    u(z) = u_max[1 − (2(z − z_c)/H)²], zero outside the channel. Defaults:
    H = 1800 µm, u_max = 0.4 mm/s (thesis §3.2.2).
    """

    def __init__(self, *, u_max_um_s: float = 400.0, height_um: float = 1800.0, centre_z_um: float = 0.0) -> None:
        if not height_um > 0:
            raise ParameterError(f"channel height must be > 0 µm, not {height_um}")
        self.u_max_um_s = float(u_max_um_s)
        self.height_um = float(height_um)
        self.centre_z_um = float(centre_z_um)

    def streamwise_um_s(self, z_um: np.ndarray) -> np.ndarray:
        """u(z) in µm/s."""
        eta = 2.0 * (np.asarray(z_um, dtype=np.float64) - self.centre_z_um) / self.height_um
        return self.u_max_um_s * np.clip(1.0 - eta**2, 0.0, None)

    def velocity_um_s(self, points_um: np.ndarray, t_s: float) -> np.ndarray:
        p = np.asarray(points_um, dtype=np.float64)
        out = np.zeros_like(p)
        out[:, 0] = self.streamwise_um_s(p[:, 2])
        return out


# --------------------------------------------------------------------------- stagnation-point flow
@dataclass(frozen=True)
class HomannProfile:
    """Homann's similarity solution: f(η) as a :class:`CubicTable` in η, and the wall shear f''(0)."""

    f: CubicTable
    eta_max: float
    wall_shear: float

    @property
    def displacement_thickness(self) -> float:
        """lim (η − f(η)) for η → ∞: the displacement thickness in units of √(ν/a)."""
        return float(self.eta_max - self.f(np.array([self.eta_max]))[0][0, 0])


@functools.lru_cache(maxsize=1)
def homann_profile(eta_max: float = 10.0, nodes: int = 4001) -> HomannProfile:
    """Solve f‴ + 2ff″ − f′² + 1 = 0, f(0) = f′(0) = 0, f′(∞) = 1 (Homann 1936) once, to 10⁻¹⁰.

    f′(η_max = 10) differs from 1 by less than 10⁻¹⁰, so beyond η_max the
    flow is the inviscid stagnation flow f = η − δ* (the table's linear
    continuation).
    """
    eta = np.linspace(0.0, eta_max, 201)
    decay = np.exp(-eta)
    solution = solve_bvp(lambda _, y: np.vstack([y[1], y[2], y[1] ** 2 - 2.0 * y[0] * y[2] - 1.0]),
                         lambda a, b: np.array([a[0], a[1], b[1] - 1.0]), eta,
                         np.vstack([eta - 1.0 + decay, 1.0 - decay, decay]), tol=1e-10, max_nodes=100_000)
    if not solution.success:
        raise RuntimeError(f"Homann's equation did not converge: {solution.message}")
    grid = np.linspace(0.0, eta_max, nodes)
    return HomannProfile(CubicTable.fit(float(grid[1]), solution.sol(grid)[0]), eta_max,
                         float(solution.y[2, 0]))


class StagnationFlow:
    """Axisymmetric stagnation-point flow against a wall (Homann 1936): an exact Navier–Stokes solution.

    u_r = a·r·f′(η), u_z = −2√(aν)·f(η), η = z_w·√(a/ν) with z_w = z −
    ``wall_z_um`` the distance from the wall (the fluid lies at z > wall) and
    r the distance from the jet axis through (``axis_x_um``, ``axis_y_um``).
    f is the cubic spline of :func:`homann_profile` and f′ its exact
    derivative, so ∇·u = 2a·f′ − 2√(aν)·f′·√(a/ν) = 0 to rounding; u = 0 on
    and below the wall. The boundary layer is √(ν/a) thick (η = 1).
    """

    def __init__(self, *, strain_rate_s: float, nu_m2_s: float = 1.0e-6, wall_z_um: float = -900.0,
                 axis_x_um: float = 0.0, axis_y_um: float = 0.0) -> None:
        if not strain_rate_s > 0:
            raise ParameterError(f"strain rate a = {strain_rate_s} 1/s: the jet must flow towards the wall; "
                                 f"give strain_rate_s > 0")
        if not nu_m2_s > 0:
            raise ParameterError(f"kinematic viscosity {nu_m2_s} m²/s must be > 0 (water at 20 °C: 1e-6)")
        self.strain_rate_s = float(strain_rate_s)
        self.nu_um2_s = float(nu_m2_s) * 1e12
        self.wall_z_um = float(wall_z_um)
        self.axis_um = (float(axis_x_um), float(axis_y_um))
        self.profile = homann_profile()

    @property
    def boundary_layer_um(self) -> float:
        """√(ν/a), µm."""
        return math.sqrt(self.nu_um2_s / self.strain_rate_s)

    def velocity_um_s(self, points_um: np.ndarray, t_s: float) -> np.ndarray:
        p = np.asarray(points_um, dtype=np.float64)
        eta = (p[:, 2] - self.wall_z_um) / self.boundary_layer_um
        f, df = (a[:, 0] for a in self.profile.f(np.maximum(eta, 0.0)))
        radial = np.where(eta > 0, self.strain_rate_s * df, 0.0)
        out = np.empty_like(p)
        out[:, 0] = radial * (p[:, 0] - self.axis_um[0])
        out[:, 1] = radial * (p[:, 1] - self.axis_um[1])
        out[:, 2] = np.where(eta > 0, -2.0 * math.sqrt(self.strain_rate_s * self.nu_um2_s) * f, 0.0)
        return out


# --------------------------------------------------------------------------- gridded cutout
class GriddedFlow:
    """A gridded velocity cutout, trilinearly interpolated (frozen or time-resolved).

    Arrays: ``x``, ``y``, ``z`` (µm, 1-D, strictly increasing) and ``u``, ``v``,
    ``w`` (µm/s) of shape (nz, ny, nx), i.e. indexed [z, y, x] like the eval
    grid; with an optional ``t`` (s, 1-D), of shape (nt, nz, ny, nx) and
    linear in time too. World axes as in the measurement box (for a channel
    cutout: x streamwise, y spanwise, z wall-normal). A point outside the
    cutout raises :class:`DatasetError`.
    """

    def __init__(self, x_um: np.ndarray, y_um: np.ndarray, z_um: np.ndarray, u: np.ndarray, v: np.ndarray,
                 w: np.ndarray, t_s: np.ndarray | None = None, *, source: str = "velocity cutout") -> None:
        axes = {"x": x_um, "y": y_um, "z": z_um} if t_s is None else {"t": t_s, "x": x_um, "y": y_um, "z": z_um}
        for name, axis in axes.items():
            axis = np.asarray(axis, dtype=np.float64)
            if axis.ndim != 1 or axis.size < 2 or not np.all(np.diff(axis) > 0) or not np.isfinite(axis).all():
                raise DatasetError(f"{source}: axis {name!r} must be 1-D, finite, strictly increasing with ≥ 2 "
                                   f"values (got shape {axis.shape})")
        grid = tuple(np.asarray(a, dtype=np.float64) for a in ((z_um, y_um, x_um) if t_s is None
                                                                 else (t_s, z_um, y_um, x_um)))
        expected = tuple(a.size for a in grid)
        for name, values in {"u": u, "v": v, "w": w}.items():
            if np.shape(values) != expected:
                order = "(nz, ny, nx)" if t_s is None else "(nt, nz, ny, nx)"
                raise DatasetError(f"{source}: array {name!r} has shape {np.shape(values)}; expected {expected} "
                                   f"= {order} from the axes")
            if not np.isfinite(values).all():
                raise DatasetError(f"{source}: array {name!r} holds NaN or infinite values")
        values = np.stack([np.asarray(a, dtype=np.float64) for a in (u, v, w)], axis=-1)
        self.source = source
        self.time_resolved = t_s is not None
        self.bounds = [(float(a[0]), float(a[-1])) for a in grid]
        self._interp = RegularGridInterpolator(grid, values, method="linear", bounds_error=False, fill_value=None)

    @classmethod
    def load(cls, path: str | Path) -> "GriddedFlow":
        """Read a cutout from ``.npz`` or ``.h5``/``.hdf5`` (datasets x, y, z, u, v, w [, t])."""
        path = Path(path)
        if not path.is_file():
            raise DatasetError(f"velocity cutout {path} does not exist: give the path of an .npz or .h5 file")
        suffix = path.suffix.lower()
        try:
            if suffix == ".npz":
                with np.load(path) as data:
                    arrays = {k: np.asarray(data[k]) for k in data.files}
            elif suffix in (".h5", ".hdf5"):
                import h5py

                with h5py.File(path, "r") as data:
                    arrays = {k: np.asarray(data[k]) for k in data.keys() if isinstance(data[k], h5py.Dataset)}
            else:
                raise DatasetError(f"velocity cutout {path}: use a .npz or .h5 file, not {suffix or 'no suffix'}")
        except (OSError, ValueError) as exc:
            raise DatasetError(f"velocity cutout {path} is not a readable {suffix} file ({exc})") from None
        missing = [k for k in ("x", "y", "z", "u", "v", "w") if k not in arrays]
        if missing:
            raise DatasetError(f"velocity cutout {path} lacks array(s) {missing}; it needs x, y, z (µm, 1-D) and "
                               f"u, v, w (µm/s, shape (nz, ny, nx)), optionally t (s)")
        return cls(arrays["x"], arrays["y"], arrays["z"], arrays["u"], arrays["v"], arrays["w"],
                   arrays.get("t"), source=f"velocity cutout {path}")

    def velocity_um_s(self, points_um: np.ndarray, t_s: float) -> np.ndarray:
        p = np.asarray(points_um, dtype=np.float64)
        query = p[:, ::-1] if not self.time_resolved else np.column_stack([np.full(len(p), t_s), p[:, ::-1]])
        low = np.array([b[0] for b in self.bounds])
        high = np.array([b[1] for b in self.bounds])
        outside = ~np.all((query >= low - 1e-9) & (query <= high + 1e-9), axis=1)
        if outside.any():
            bad = p[np.argmax(outside)]
            names = "zyx" if not self.time_resolved else "tzyx"
            ranges = ", ".join(f"{n} ∈ [{lo:g}, {hi:g}]" for n, (lo, hi) in zip(names, self.bounds))
            where = ", ".join(f"{c:.6g}" for c in bad)
            raise DatasetError(f"{self.source}: point (x, y, z) = ({where}) µm at t = {t_s:g} s "
                               f"lies outside the cutout ({ranges}); supply a larger cutout")
        return self._interp(query)
