"""Velocity fields that displace the tagged beamlets, and their RK4 advection.

World coordinates are the measurement box's (x, y, z) in µm, velocities in
µm/s, time in s. Three flows (DESIGN.md §3):

* :class:`PoiseuilleFlow`: u(z) = u_max[1 − (2z/H)²] along x (thesis Eq. 3.4).
* :class:`SyntheticChannelFlow`: a synthetic near-wall turbulent channel flow
  at Re_τ = 5200 standing in for JHTDB channel5200 (thesis §3.2.2).
* :class:`GriddedFlow`: a user-supplied gridded velocity cutout (e.g. JHTDB).

The channel flow's wall-normal axis is the optical axis z (wall distance
y_w = z − z_wall), its streamwise axis x and its spanwise axis y.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Protocol

import numpy as np
from numpy.polynomial import chebyshev
from scipy.interpolate import RegularGridInterpolator

from bench.errors import DatasetError, ParameterError


class Flow(Protocol):
    """A velocity field u(X, t)."""

    def velocity_um_s(self, points_um: np.ndarray, t_s: float) -> np.ndarray:
        """Velocity (N, 3) in µm/s at points (N, 3) in µm and time ``t_s``."""
        ...


def rk4_steps(duration_s: float, max_step_s: float) -> int:
    """Number of equal RK4 steps no longer than ``max_step_s`` covering ``|duration_s|``."""
    if not max_step_s > 0:
        raise ParameterError(f"the RK4 step must be > 0 s, not {max_step_s}")
    return max(1, math.ceil(abs(duration_s) / max_step_s - 1e-9))


def advect(flow: Flow, points_um: np.ndarray, t0_s: float, t1_s: float, *, max_step_s: float) -> np.ndarray:
    """Positions at ``t1_s`` of the particles at ``points_um`` (N, 3) at ``t0_s``.

    Classical fixed-step RK4 with ``rk4_steps(t1 − t0, max_step_s)`` equal
    steps. ``t1_s < t0_s`` integrates backwards: the inverse flow map Φ⁻¹.
    """
    p = np.array(points_um, dtype=np.float64, copy=True)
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


# --------------------------------------------------------------------------- channel flow statistics
# Reichardt's law U⁺ = ln(1 + κy⁺)/κ + C[1 − e^(−y⁺/χ) − (y⁺/χ)e^(−y⁺/b)] with its
# constants least-squares fitted to Lee & Moser (2015), Re_τ = 5200, y⁺ ≤ 1200:
# within 0.8 % of the DNS for y⁺ ≥ 0.1 (0.55 % for 30 ≤ y⁺ ≤ 1000).
REICHARDT = (0.39297852, 7.03291935, 7.94644666, 3.86430218)  # κ, C, χ, b
# JHTDB channel5200 runs at U_b = 1, δ = 1 with u_τ = 0.0414872 (Lee & Moser 2015).
BULK_VELOCITY_PLUS = 1.0 / 0.0414872
# rms profiles u'⁺, v'⁺, w'⁺ = ξ^p · Σ c_i T_i(2ξ/ξ_max − 1), ξ = ln(1 + y⁺), p = 1, 2, 1
# (no-slip: u', w' ∝ y, v' ∝ y²): Chebyshev fits to Lee & Moser (2015), Re_τ = 5200,
# for y⁺ ≤ 2000, within 1.1 % (u'), 0.45 % (v'), 0.18 % (w') for y⁺ ≥ 0.5.
RMS_FIT_Y_PLUS_MAX = 2000.0
_RMS_POWERS = np.array([1, 2, 1])
_RMS_CHEBYSHEV = np.array([  # columns u', v', w'
    (0.567287, -0.245276, -0.241322, 0.198906, -0.0299634, -0.0834714, 0.057763, 0.0112638,
     -0.0319943, 0.0101041, 0.0067491, -0.00529224),
    (0.0363254, -0.00317918, -0.0264258, 0.0078727, 0.00666796, -0.00472041, -0.00126747,
     0.00171353, 0.000227706, -0.000641717, 3.49521e-05, 0.000150186),
    (0.326261, -0.119624, -0.109082, 0.0569237, 0.00386156, -0.0158795, 0.00226128,
     0.00272572, -0.000458593, -0.000966403, 0.000110698, 0.00021758),
]).T


def mean_velocity_plus(y_plus: np.ndarray) -> np.ndarray:
    """Mean streamwise velocity U⁺(y⁺) (Reichardt's law, constants above); 0 below the wall."""
    kappa, c, chi, b = REICHARDT
    y = np.clip(np.asarray(y_plus, dtype=np.float64), 0.0, None)
    return np.log1p(kappa * y) / kappa + c * (1.0 - np.exp(-y / chi) - (y / chi) * np.exp(-y / b))


def rms_plus(y_plus: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lee & Moser rms profiles u'⁺, v'⁺, w'⁺ at y⁺ and the slope dv'⁺/dy⁺.

    Clamped to the fit range [0, RMS_FIT_Y_PLUS_MAX], where the slope is 0.
    """
    raw = np.asarray(y_plus, dtype=np.float64)
    y = np.clip(raw, 0.0, RMS_FIT_Y_PLUS_MAX)
    xi = np.log1p(y)
    scale = 2.0 / math.log1p(RMS_FIT_Y_PLUS_MAX)
    t = scale * xi - 1.0
    series = chebyshev.chebval(t, _RMS_CHEBYSHEV)  # (3, ...)
    u, v, w = (xi**p * s for p, s in zip(_RMS_POWERS, series))
    d_series = chebyshev.chebval(t, chebyshev.chebder(_RMS_CHEBYSHEV[:, 1])) * scale
    slope = (2.0 * xi * series[1] + xi**2 * d_series) / (1.0 + y)
    return u, v, w, np.where((raw >= 0.0) & (raw <= RMS_FIT_Y_PLUS_MAX), slope, 0.0)


# --------------------------------------------------------------------------- Fourier tensor fields
# A scalar field on the wall frame (x streamwise, y wall-normal, z spanwise, wall units)
# Σ_{a,b,m,n} T[a,b,m,n]·X_a,m·Z_b,n with X_0 = cos θ_m, X_1 = sin θ_m, θ_m = k_m(x − U_c t) + κ_m y,
# Z_0 = cos φ_n, Z_1 = sin φ_n, φ_n = q_n z + σ_n y, is stored as T (2, 2, K, K); its exact
# derivatives are again such arrays.


def _d_x(t: np.ndarray, k: np.ndarray) -> np.ndarray:
    """∂/∂ of the x factor with wavenumbers k: cos → −k sin, sin → k cos."""
    return np.stack([k[:, None] * t[1], -k[:, None] * t[0]])


def _d_z(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """∂/∂ of the z factor with wavenumbers q."""
    return np.stack([q * t[:, 1], -q * t[:, 0]], axis=1)


def _mean_product(a: np.ndarray, b: np.ndarray) -> float:
    """Plane average ⟨A·B⟩ over x, z at any fixed y (distinct k_m > 0 and q_n > 0)."""
    return 0.25 * float(np.sum(a * b))


class _ModeFamily:
    """Random Fourier modes of one potential: log-spaced wavelengths, inclined in y.

    ``lambda_x``, ``lambda_z`` are wavelength ranges in wall units; each of the
    ``n`` wavenumbers per axis lies in the middle half of its logarithmic bin,
    so neighbours differ by ≥ half a bin and disjoint bands keep all modes distinct.
    ``weight(k, q)`` sets the amplitude of each mode.
    """

    def __init__(self, rng: np.random.Generator, n: int, lambda_x: tuple[float, float],
                 lambda_z: tuple[float, float], weight, tilt_deg: tuple[float, float]) -> None:
        def wavenumbers(lo: float, hi: float) -> np.ndarray:
            edges = np.linspace(math.log(2 * math.pi / hi), math.log(2 * math.pi / lo), n + 1)
            return np.exp(edges[:-1] + (0.25 + 0.5 * rng.random(n)) * np.diff(edges))

        self.k = wavenumbers(*lambda_x)
        self.q = wavenumbers(*lambda_z)
        # Structures lean downstream away from the wall (streamwise factor) and
        # have round-ish cross-sections in the y-z plane (spanwise factor).
        self.kappa = self.k * np.tan(np.radians(rng.uniform(*tilt_deg, size=n)))
        self.sigma = self.q * rng.uniform(0.5, 1.0, size=n) * rng.choice([-1.0, 1.0], size=n)
        self.potential = rng.standard_normal((2, 2, n, n)) * weight(self.k[:, None], self.q[None, :])

    def dx(self, t: np.ndarray) -> np.ndarray:
        return _d_x(t, self.k)

    def dz(self, t: np.ndarray) -> np.ndarray:
        return _d_z(t, self.q)

    def dy(self, t: np.ndarray) -> np.ndarray:
        return _d_x(t, self.kappa) + _d_z(t, self.sigma)


class _FourierFields:
    """Tensor fields of several mode families, evaluated together.

    All phases come from one product (N, 3) @ (3, Σ 2K) of the points
    (x − U_c t, y, z) with the families' wavenumbers; cosines, sines and the
    contractions (one GEMM per family and x factor) run in ``dtype``:
    float32 uses SIMD trigonometry (about 10⁻⁶ relative error), float64 is
    exact to rounding.
    """

    def __init__(self, families: list[_ModeFamily], fields: list[list[np.ndarray]], dtype: type) -> None:
        self.dtype = dtype
        columns, self.blocks = [], []
        offset = 0
        for family, family_fields in zip(families, fields):
            n = family.k.size
            w = np.zeros((3, 2 * n))
            w[0, :n], w[1, :n] = family.k, family.kappa
            w[1, n:], w[2, n:] = family.sigma, family.q
            columns.append(w)
            stack = np.stack(family_fields)  # [field, a, b, m, n]
            # Rows m, columns (field, b, n), one matrix per x factor a (cos, sin).
            matrices = [np.ascontiguousarray(stack[:, a].transpose(2, 0, 1, 3).reshape(n, -1), dtype=dtype)
                        for a in (0, 1)]
            self.blocks.append((offset, n, len(family_fields), matrices))
            offset += 2 * n
        self.phases = np.concatenate(columns, axis=1).astype(dtype)

    def evaluate(self, points: np.ndarray) -> list[np.ndarray]:
        """Per family, the values (N, fields) at wall-unit points (x − U_c t, y, z) (N, 3)."""
        angles = points.astype(self.dtype) @ self.phases
        cos, sin = np.cos(angles), np.sin(angles)
        out = []
        for offset, n, n_fields, (from_cos, from_sin) in self.blocks:
            xs, zs = slice(offset, offset + n), slice(offset + n, offset + 2 * n)
            partial = (cos[:, xs] @ from_cos + sin[:, xs] @ from_sin).reshape(len(points), n_fields, 2, n)
            values = (np.einsum("pfn,pn->pf", partial[:, :, 0], cos[:, zs])
                      + np.einsum("pfn,pn->pf", partial[:, :, 1], sin[:, zs]))
            out.append(values.astype(np.float64))
        return out


# Wavelength bands (λx⁺, λz⁺) of the mode families, disjoint in x so every mode is distinct.
# Vortices carry v'; near the wall v' ∝ y² is fixed by the DNS and continuity makes their
# u' and w' ∝ y, so they must be small (≲ 180 wall units) to stay within the u', w' budgets
# (no envelope is clipped for y⁺ ≥ 0.05 over 40 tested seeds). Streaks: long in x, spaced
# ≥ 100 in z. Spanwise motions: wide in z. The smallest wavelength, 90 δ_ν = 156 µm, keeps
# the inverse flow map smooth on a 24 µm lattice (ground truth map_stride 4).
FAMILY_BANDS = {
    "vortices": ((90.0, 160.0), (110.0, 200.0)),
    "streaks": ((400.0, 4000.0), (100.0, 400.0)),
    "spanwise": ((250.0, 400.0), (150.0, 1000.0)),
}
TILT_DEG = (5.0, 15.0)  # inclination of the streamwise factor to the wall
_CHUNK_POINTS = 4096


class SyntheticChannelFlow:
    """Synthetic near-wall turbulent channel flow with Lee & Moser (Re_τ = 5200) statistics.

    Mean: U⁺(y⁺) by Reichardt's law. Fluctuations: solenoidal by construction,
    u' = ∇×∇×(g(y)F e_y) + ∇×(h_s(y)G e_y) + ∇×(h_t(y)H e_y), a poloidal
    potential (quasi-streamwise vortices: carries v', plus u', w') and two
    toroidal ones (streaks: u'; spanwise motions: w'), each a random Fourier
    series (bands in ``FAMILY_BANDS``) with modes inclined in y, frozen and
    convected at U_c⁺ = ``convection_plus`` (Taylor). The envelopes are applied
    to the *potentials*, not to the velocity: g enters through g and its exact
    derivative g', so ∇·u' = 0 holds identically (rescaling velocity
    components by y-dependent rms profiles would break it).

    With the modes of the three families distinct, the x-z plane averages of
    u'², v'², w'² at height y are exact quadratic forms in (g, g', h_s, h_t);
    g = v'_LM/√⟨v₁²⟩ matches v' exactly and (h_s², h_t²) solve the 2 × 2
    linear system for u' and w'. The compromise: the rms profiles hold as
    averages over x-z planes many wavelengths wide (not in a single 1.5 mm
    window), the spectra do not grow with y (no attached-eddy scaling), the
    Reynolds shear stress comes only from the modes' inclination and is
    weaker than in the DNS, and where the vortex family alone exceeds the
    target u' or w' its toroidal envelope is clipped to 0 (seen only below
    y⁺ = 0.05, if at all).

    Physical mapping (thesis §3.2.2): the wall at z = ``wall_z_um``, half
    height δ, viscous length δ_ν = δ/Re_τ, u_τ = ν/δ_ν, U_b = 24.10 u_τ.
    """

    def __init__(
        self,
        *,
        seed: int = 0,
        re_tau: float = 5200.0,
        half_height_um: float = 9000.0,
        nu_m2_s: float = 1.0e-6,
        wall_z_um: float = -900.0,
        modes_per_axis: int = 4,
        convection_plus: float = 10.0,
        single_precision: bool = True,
    ) -> None:
        if not (re_tau > 0 and half_height_um > 0 and nu_m2_s > 0 and modes_per_axis >= 1):
            raise ParameterError("channel flow needs re_tau, half_height_um, nu_m2_s > 0 and modes_per_axis ≥ 1")
        self.re_tau = float(re_tau)
        self.half_height_um = float(half_height_um)
        self.nu_um2_s = float(nu_m2_s) * 1e12
        self.wall_z_um = float(wall_z_um)
        self.convection_plus = float(convection_plus)
        rng = np.random.default_rng(int(seed))
        n = int(modes_per_axis)
        self.vortices, self.streaks, self.spanwise = (
            _ModeFamily(rng, n, *FAMILY_BANDS[name], weight, TILT_DEG)
            for name, weight in (("vortices", lambda k, q: 1.0 / (k**2 + q**2)),
                                 ("streaks", lambda k, q: 1.0 / q), ("spanwise", lambda k, q: 1.0 / k))
        )
        v, f = self.vortices, self.vortices.potential
        f_x, f_z = v.dx(f), v.dz(f)
        f_xy, f_zy = v.dy(f_x), v.dy(f_z)
        v1 = -(v.dx(f_x) + v.dz(f_z))
        s, g = self.streaks, self.streaks.potential
        p, h = self.spanwise, self.spanwise.potential
        # u = g'f_x + g f_xy, v = g v1, w = g'f_z + g f_zy; toroidal u = −h ∂G/∂z, w = h ∂G/∂x.
        self._fields = _FourierFields(
            [v, s, p],
            [[f_x, f_xy, v1, f_z, f_zy], [-s.dz(g), s.dx(g)], [-p.dz(h), p.dx(h)]],
            np.float32 if single_precision else np.float64,
        )

        m = _mean_product
        self._v_norm = math.sqrt(m(v1, v1))
        self._vortex_u = np.array([[m(f_x, f_x), m(f_x, f_xy)], [m(f_xy, f_x), m(f_xy, f_xy)]])
        self._vortex_w = np.array([[m(f_z, f_z), m(f_z, f_zy)], [m(f_zy, f_z), m(f_zy, f_zy)]])
        gs_u, gs_w = m(s.dz(g), s.dz(g)), m(s.dx(g), s.dx(g))
        gt_u, gt_w = m(p.dz(h), p.dz(h)), m(p.dx(h), p.dx(h))
        self._toroidal = np.array([[gs_u, gt_u], [gs_w, gt_w]])

    # ----------------------------------------------------------------- scales
    @property
    def viscous_length_um(self) -> float:
        """δ_ν = δ/Re_τ, µm."""
        return self.half_height_um / self.re_tau

    @property
    def friction_velocity_um_s(self) -> float:
        """u_τ = ν/δ_ν, µm/s."""
        return self.nu_um2_s / self.viscous_length_um

    @property
    def bulk_velocity_um_s(self) -> float:
        return BULK_VELOCITY_PLUS * self.friction_velocity_um_s

    @property
    def convective_time_s(self) -> float:
        """The convective time unit δ/U_b, s."""
        return self.half_height_um / self.bulk_velocity_um_s

    # ----------------------------------------------------------------- field
    def envelopes(self, y_plus: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """g, g', h_s, h_t at wall distances y⁺ (see the class docstring)."""
        u_rms, v_rms, w_rms, v_slope = rms_plus(y_plus)
        g, dg = v_rms / self._v_norm, v_slope / self._v_norm
        a, b = self._vortex_u, self._vortex_w
        rest_u = u_rms**2 - (dg * dg * a[0, 0] + 2 * g * dg * a[0, 1] + g * g * a[1, 1])
        rest_w = w_rms**2 - (dg * dg * b[0, 0] + 2 * g * dg * b[0, 1] + g * g * b[1, 1])
        (su, tu), (sw, tw) = self._toroidal
        det = su * tw - tu * sw
        h_s2 = (rest_u * tw - tu * rest_w) / det
        h_t2 = (su * rest_w - sw * rest_u) / det
        return g, dg, np.sqrt(np.clip(h_s2, 0.0, None)), np.sqrt(np.clip(h_t2, 0.0, None))

    def fluctuations_plus(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, t: float) -> np.ndarray:
        """(u', v', w')⁺ (N, 3) in the wall frame at wall-unit x, y (from the wall), z and t⁺."""
        above = y > 0.0
        g, dg, h_s, h_t = self.envelopes(y)
        fv, fs, ft = self._fields.evaluate(np.column_stack([x - self.convection_plus * t, y, z]))
        u = dg * fv[:, 0] + g * fv[:, 1] + h_s * fs[:, 0] + h_t * ft[:, 0]
        v = g * fv[:, 2]
        w = dg * fv[:, 3] + g * fv[:, 4] + h_s * fs[:, 1] + h_t * ft[:, 1]
        return np.where(above[:, None], np.column_stack([u, v, w]), 0.0)

    def velocity_um_s(self, points_um: np.ndarray, t_s: float) -> np.ndarray:
        p = np.asarray(points_um, dtype=np.float64)
        if len(p) > _CHUNK_POINTS:  # cache-sized blocks, small single-threaded GEMMs
            return np.concatenate([self.velocity_um_s(p[i : i + _CHUNK_POINTS], t_s)
                                   for i in range(0, len(p), _CHUNK_POINTS)])
        scale = self.viscous_length_um
        x, y = p[:, 0] / scale, (p[:, 2] - self.wall_z_um) / scale
        z = p[:, 1] / scale
        t_plus = t_s * self.friction_velocity_um_s / scale
        fluct = self.fluctuations_plus(x, y, z, t_plus)
        out = np.empty_like(p)
        out[:, 0] = mean_velocity_plus(y) + fluct[:, 0]
        out[:, 1] = fluct[:, 2]  # spanwise
        out[:, 2] = fluct[:, 1]  # wall-normal
        out *= self.friction_velocity_um_s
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
