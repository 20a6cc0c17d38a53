"""A synthetic near-wall turbulent channel flow at Re_τ = 5200, standing in for JHTDB channel5200 (thesis §3.2.2).

The mean profile follows Reichardt's law fitted to Lee & Moser (2015); the
fluctuations are divergence-free attached-eddy families scaled to the Lee &
Moser rms and shear-stress profiles (:class:`SyntheticChannelFlow`). The
wall-normal axis is the optical axis z (wall distance y_w = z − z_wall), the
streamwise axis x and the spanwise axis y; positions in µm, velocities in µm/s.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.polynomial import chebyshev

from bench.core.errors import ParameterError
from bench.simulation.flows import CubicTable, cubic_at

# Reichardt's law U⁺ = ln(1 + κy⁺)/κ + C[1 − e^(−y⁺/χ) − (y⁺/χ)e^(−y⁺/b)] with its
# constants least-squares fitted to Lee & Moser (2015), Re_τ = 5200, y⁺ ≤ 1200:
# within 0.8 % of the DNS for y⁺ ≥ 0.1 (0.55 % for 30 ≤ y⁺ ≤ 1000).
# --------------------------------------------------------------------------- channel flow statistics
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


# Correlation coefficient of the shear stress ρ = −u'v'⁺/(u'⁺v'⁺) = Σ c_i T_i(2ξ/ξ_max − 1), ξ = ln(1 + y⁺):
# a Chebyshev fit to Lee & Moser (2015), Re_τ = 5200, y⁺ ≤ 2000. With the rms fits, −u'v'⁺ = ρ·u'⁺·v'⁺ is within
# 1.5 % of the DNS for y⁺ ≥ 0.05 (0.6 % for 30 ≤ y⁺ ≤ 1000); its peak is 0.957 at y⁺ ≈ 100 (DNS: 0.956).
_RHO_CHEBYSHEV = np.array([0.326491, 0.0827242, -0.0485464, 0.0364017, -0.00633779, -0.0129677, 0.0114937,
                           -0.00148758, -0.00714127, 0.00535255, -0.000199108, -0.00180968])


def shear_stress_plus(y_plus: np.ndarray) -> np.ndarray:
    """Lee & Moser Reynolds shear stress u'v'⁺ (negative) at y⁺, clamped to the fit range like :func:`rms_plus`."""
    u, v, _, _ = rms_plus(y_plus)
    y = np.clip(np.asarray(y_plus, dtype=np.float64), 0.0, RMS_FIT_Y_PLUS_MAX)
    rho = chebyshev.chebval(2.0 * np.log1p(y) / math.log1p(RMS_FIT_Y_PLUS_MAX) - 1.0, _RHO_CHEBYSHEV)
    return -rho * u * v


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


@njit(fastmath=True, cache=True, nogil=True)
def _angles(phases: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray, out: np.ndarray) -> None:
    """out[a, p] = phases[a] · (x[p], y[p], z[p])."""
    for a in range(phases.shape[0]):
        kx, ky, kz = phases[a, 0], phases[a, 1], phases[a, 2]
        for p in range(x.size):
            out[a, p] = kx * x[p] + ky * y[p] + kz * z[p]


@njit(fastmath=True, cache=True, nogil=True)
def _contract(cos: np.ndarray, sin: np.ndarray, tensors: np.ndarray, blocks: np.ndarray, out: np.ndarray) -> None:
    """out[f, p] = Σ_ij tensors[f, i, j]·X_i[p]·Z_j[p] with the factors of the potential ``blocks[f]``.

    Rows 2K·b … 2K·b + K − 1 of ``cos``, ``sin`` (angles × points) are the x
    angles of potential b, the next K rows its z angles; X = (cos, sin) of
    the x angles, Z of the z angles. Points run innermost (SIMD).
    """
    n_fields, two_k = tensors.shape[0], tensors.shape[1]
    k = two_k // 2
    for f in range(n_fields):
        base = two_k * blocks[f]
        row = out[f]
        row[:] = 0.0
        for i in range(two_k):
            x = cos[base + i] if i < k else sin[base + i - k]
            for j in range(two_k):
                z = cos[base + k + j] if j < k else sin[base + j]
                w = tensors[f, i, j]
                for p in range(row.size):
                    row[p] += w * x[p] * z[p]


class _FourierFields:
    """Tensor fields of several potentials, evaluated together.

    All angles come from the points (x − U_c t, y, z) and the potentials'
    wavenumbers; cosines and sines (numpy, SIMD) and the contraction
    (:func:`_contract`) run in ``dtype``: float32 has about 10⁻⁶ relative
    error, float64 is exact to rounding.
    """

    def __init__(self, families: list[_ModeFamily], fields: list[list[np.ndarray]], dtype: type) -> None:
        self.dtype = dtype
        rows, tensors, blocks = [], [], []
        for b, (family, family_fields) in enumerate(zip(families, fields)):
            n = family.k.size
            x_angles = np.column_stack([family.k, family.kappa, np.zeros(n)])
            z_angles = np.column_stack([np.zeros(n), family.sigma, family.q])
            rows += [x_angles, z_angles]
            tensors += [t.transpose(0, 2, 1, 3).reshape(2 * n, 2 * n) for t in family_fields]  # [(a, m), (b, n)]
            blocks += [b] * len(family_fields)
        self.phases = np.concatenate(rows).astype(dtype)
        self.tensors = np.ascontiguousarray(tensors, dtype=dtype)
        self.blocks = np.array(blocks, dtype=np.int64)

    def evaluate(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """The fields (fields, N), in the given order, at the wall-unit points x − U_c t, y, z (N,)."""
        x, y, z = (np.ascontiguousarray(a, dtype=self.dtype) for a in (x, y, z))
        angles = np.empty((len(self.phases), x.size), dtype=self.dtype)
        _angles(self.phases, x, y, z, angles)
        out = np.empty((len(self.tensors), x.size), dtype=self.dtype)
        _contract(np.cos(angles), np.sin(angles), self.tensors, self.blocks, out)
        return out


# Attached eddies: scale families centred at the heights y⁺ (equally spaced in ξ = ln(1 + y⁺), by ln 8), each
# with every wavelength of FAMILY_BANDS times its scale, so structures grow with the wall distance; the
# near-wall family keeps the viscous scales. Between two centres the families hand over within the middle
# RAMP fraction of the gap (1: all of it, the gentlest hand-over; a point sees at most two families).
SCALE_FAMILIES = ((15.0, 1.0), (127.0, 1.7), (1023.0, 3.0))  # (centre y⁺, scale)


RAMP = 1.0


# Wavelength bands (λx⁺, λz⁺) of the potentials of a family at scale 1: vortices (poloidal: v', shear stress),
# streaks (toroidal: u'), spanwise motions (toroidal: w'). Near the wall v' ∝ y² is fixed by the DNS and
# continuity ties horizontal motion ∝ y to it, ∝ 1/|k_h| per mode, so the vortices must be small (λz⁺ ≤ 120)
# to stay within the u', w' budgets, and long in x (λx⁺ ≥ λz⁺) so that the shear-stress part −cF adds little
# w'; streaks are long in x and spaced ≥ 100 in z. λx⁺ is capped at LAMBDA_X_MAX_PLUS (14 mm), so that the
# 1.5 mm window holds a useful part of the longest mode.
FAMILY_BANDS = {
    "vortices": ((120.0, 240.0), (70.0, 120.0)),
    "streaks": ((400.0, 4000.0), (100.0, 400.0)),
    "spanwise": ((250.0, 400.0), (150.0, 1000.0)),
}


LAMBDA_X_MAX_PLUS = 8000.0


TILT_DEG = (5.0, 15.0)  # inclination of the streamwise factor to the wall


SMOOTHING = 0.02  # of a family's share of u'², w'²: where a toroidal envelope would turn negative


MIN_CONVECTION_PLUS = 10.0  # each family convects at U⁺ of its centre height, near-wall ones at 10 u_τ


_ENVELOPE_NODES = 2049  # envelopes tabulated uniformly in ξ from the wall to RMS_FIT_Y_PLUS_MAX


_CHUNK_POINTS = 4096


def _x_antiderivative(t: np.ndarray, k: np.ndarray) -> np.ndarray:
    """∂_x⁻¹ of a tensor field: cos θ → sin θ/k, sin θ → −cos θ/k (so that ∂_x of it is the field again)."""
    return np.stack([-t[1] / k[:, None], t[0] / k[:, None]])


def _z_antiderivative(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """∂_z⁻¹ of a tensor field, like :func:`_x_antiderivative` for the z factor."""
    return np.stack([-t[:, 1] / q, t[:, 0] / q], axis=1)


def _smooth_positive(x: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """max(x, 0) rounded over ±SMOOTHING·scale, so that √ of it stays smooth where x changes sign."""
    a2 = (SMOOTHING * scale) ** 2
    root = np.sqrt(x**2 + a2)
    below = 0.5 * np.divide(a2, root - x, out=np.zeros_like(x), where=root - x > 0)  # no cancellation
    return np.where(x > 0, 0.5 * (x + root), below)


def _windows(xi: np.ndarray) -> np.ndarray:
    """√w_j(ξ) (families, len(ξ)): a smooth partition Σ w_j = 1 of the wall distance among SCALE_FAMILIES.

    w_j ∝ φ_j²: φ_j = 1 within (1 − RAMP)/2 gaps Δ of the centre ξ_j (and below the first, above the
    last), falling to 0 at (1 + RAMP)/2 gaps as 1 − S, S the quintic smoothstep; so √w_j is C² and
    the velocity, which holds its derivative, C¹.
    """
    centres = np.log1p([y for y, _ in SCALE_FAMILIES])
    spacing = float(np.diff(centres).mean()) if len(centres) > 1 else 1.0
    offset = np.abs(xi[None, :] - centres[:, None]) / spacing
    offset[0, xi < centres[0]] = 0.0
    offset[-1, xi > centres[-1]] = 0.0
    ramp = np.clip((offset - 0.5 * (1.0 - RAMP)) / RAMP, 0.0, 1.0)
    bumps = 1.0 - ramp**3 * (10.0 - 15.0 * ramp + 6.0 * ramp**2)
    return bumps / np.sqrt(np.sum(bumps**2, axis=0))


class _ScaleFamily:
    """Three potentials at one scale whose envelopes live in one window of the wall distance.

    In wall units, with F the vortex potential and H_s, H_t the streak and
    spanwise ones (random Fourier series, :class:`_ModeFamily`), the family's
    velocity is ∇×∇×(gF e_y) + ∇×(c ∂_z⁻¹F e_y) + ∇×(d ∂_x⁻¹∂_zF e_y)
    + ∇×(h_s H_s e_y) + ∇×(h_t H_t e_y):

        u' = g′F_x + g F_xy − c F − d ∂_x⁻¹∂_z²F − h_s ∂_zH_s − h_t ∂_zH_t,   v' = −g ∇_h²F,
        w' = (g′ + d) F_z + g F_zy + c ∂_x∂_z⁻¹F + h_s ∂_xH_s + h_t ∂_xH_t,

    each term solenoidal for any envelopes g, c, d, h_s, h_t of y. The
    second term's u' = −cF is correlated with v' = g(k² + q²)F mode by mode
    and carries the Reynolds shear stress; the third cancels the F_z part of
    w' (near the wall g′F_z alone would exceed w'², as v' ∝ y² and w' ∝ y).
    The plane averages of u'², v'², w'² and u'v' are exact quadratic forms in
    the envelopes, so at every height g gives v'² exactly, c then u'v', d
    the projection, and (h_s², h_t²) the rest of u'² and w'², each times the
    family's share w_j(y) of the wall distance.
    """

    def __init__(self, rng: np.random.Generator, n: int, scale: float, convection_plus: float, window: np.ndarray,
                 xi: np.ndarray, dtype: type) -> None:
        def bands(name: str) -> tuple[tuple[float, float], tuple[float, float]]:
            (x0, x1), (z0, z1) = FAMILY_BANDS[name]
            lambda_x = (min(scale * x0, LAMBDA_X_MAX_PLUS / 2), min(scale * x1, LAMBDA_X_MAX_PLUS))
            return lambda_x, (scale * z0, scale * z1)

        self.convection_plus = convection_plus
        v, s, p = (_ModeFamily(rng, n, *bands(name), weight, TILT_DEG)
                   for name, weight in (("vortices", lambda k, q: 1.0 / (k**2 + q**2)),
                                        ("streaks", lambda k, q: 1.0 / q), ("spanwise", lambda k, q: 1.0 / k)))
        f = v.potential
        f_x, f_z = v.dx(f), v.dz(f)
        u_basis = [f_x, v.dy(f_x), -f, -_x_antiderivative(v.dz(f_z), v.k)]
        w_basis = [f_z, v.dy(f_z), v.dx(_z_antiderivative(f, v.q))]
        v1 = -(v.dx(f_x) + v.dz(f_z))
        g_s, g_t = s.potential, p.potential
        toroidal = [[-s.dz(g_s), s.dx(g_s)], [-p.dz(g_t), p.dx(g_t)]]
        # Field order, as _add_family combines them: F_x, F_xy, −F, −∂_x⁻¹∂_z²F, v₁ = −∇_h²F, F_z, F_zy,
        # ∂_x∂_z⁻¹F, −∂_zH_s, ∂_xH_s, −∂_zH_t, ∂_xH_t.
        self.fields = _FourierFields([v, s, p], [u_basis + [v1] + w_basis, *toroidal], dtype)

        m = _mean_product
        gram_u = np.array([[m(a, b) for b in u_basis] for a in u_basis])
        gram_w = np.array([[m(a, b) for b in w_basis] for a in w_basis])
        uv = np.array([m(a, v1) for a in u_basis])
        (su, sw), (tu, tw) = ([m(c, c) for c in pair] for pair in toroidal)

        y = np.expm1(xi)
        u_rms, v_rms, w_rms, _ = rms_plus(y)
        norm = math.sqrt(m(v1, v1))
        step = float(xi[1] - xi[0])
        g = window * v_rms / norm
        dg = CubicTable.fit(step, g)(xi)[1][:, 0] / (1.0 + y)  # as the velocity will see it
        ratio = np.divide(shear_stress_plus(y), v_rms, out=np.zeros_like(y), where=v_rms > 0)
        c = (window * ratio * norm - dg * uv[0] - g * uv[1]) / uv[2]  # ⟨∂_x⁻¹∂_z²F v₁⟩ = 0
        # d shares the horizontal motion that continuity ties to ∂v'/∂y between u' and w': it minimises
        # u'²/U + w'²/V of the parts above, U and V the family's shares of u'² and w'².
        share_u, share_w = window**2 * u_rms**2, window**2 * w_rms**2
        b_u = (dg * gram_u[0, 3] + g * gram_u[1, 3] + c * gram_u[2, 3]) / np.maximum(share_u, 1e-300)
        b_w = (dg * gram_w[0, 0] + g * gram_w[1, 0] + c * gram_w[2, 0]) / np.maximum(share_w, 1e-300)
        d = -(b_u + b_w) / (gram_u[3, 3] / np.maximum(share_u, 1e-300) + gram_w[0, 0] / np.maximum(share_w, 1e-300))
        a_u, a_w = np.stack([dg, g, c, d]), np.stack([dg + d, g, c])
        rest_u = share_u - np.einsum("in,ij,jn->n", a_u, gram_u, a_u)
        rest_w = share_w - np.einsum("in,ij,jn->n", a_w, gram_w, a_w)
        det = su * tw - tu * sw
        h_s2, h_t2 = (rest_u * tw - tu * rest_w) / det, (su * rest_w - sw * rest_u) / det
        h_s2, h_t2 = _smooth_positive(h_s2, share_u / su), _smooth_positive(h_t2, share_w / tw)
        self.envelopes = CubicTable.fit(step, np.column_stack([g, c, d, np.sqrt(h_s2), np.sqrt(h_t2)]))

    def add_velocity_plus(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, index: np.ndarray,
                          out: np.ndarray) -> None:
        """Add this family's (u', v', w')⁺ at the points ``index`` of wall-unit x (convected frame), y > 0,
        z (N,) to ``out`` (M, 3)."""
        fields = self.fields.evaluate(x, y, z)
        _add_family(fields, np.log1p(y), y, self.envelopes.step, self.envelopes.coefficients, index, out)


@njit(cache=True, nogil=True)
def _add_family(fields: np.ndarray, xi: np.ndarray, y: np.ndarray, step: float, envelopes: np.ndarray,
                index: np.ndarray, out: np.ndarray) -> None:
    """out[index[p]] += (u', v', w') of a :class:`_ScaleFamily` from its fields (in its order) and the
    coefficients of its envelopes (g, c, d, h_s, h_t) over ξ = ln(1 + y)."""
    for p in range(index.size):
        g, g_xi = cubic_at(envelopes, step, xi[p], 0)
        c, _ = cubic_at(envelopes, step, xi[p], 1)
        d, _ = cubic_at(envelopes, step, xi[p], 2)
        h_s, _ = cubic_at(envelopes, step, xi[p], 3)
        h_t, _ = cubic_at(envelopes, step, xi[p], 4)
        dg = g_xi / (1.0 + y[p])
        f = fields[:, p]
        q = index[p]
        out[q, 0] += dg * f[0] + g * f[1] + c * f[2] + d * f[3] + h_s * f[8] + h_t * f[10]
        out[q, 1] += g * f[4]
        out[q, 2] += (dg + d) * f[5] + g * f[6] + c * f[7] + h_s * f[9] + h_t * f[11]


class SyntheticChannelFlow:
    """Synthetic near-wall turbulent channel flow with Lee & Moser (Re_τ = 5200) statistics.

    Mean: U⁺(y⁺) by Reichardt's law. Fluctuations: the sum of the
    SCALE_FAMILIES (:class:`_ScaleFamily`), attached eddies whose wavelengths
    grow with their height and whose envelopes share out the wall distance
    smoothly; each family is frozen and convected at U⁺ of its centre height
    (at least MIN_CONVECTION_PLUS, Taylor). The envelopes scale the
    *potentials*, so ∇·u' = 0 holds identically (g enters with its exact
    derivative g′), and they are fitted so that the x-z plane averages of
    u'², v'², w'² and u'v' equal the Lee & Moser profiles at every height
    (exact for the realised modes; within 2 % where a family's window starts,
    and its poloidal part alone exceeds its share of u'² or w'², so that the
    toroidal envelope is rounded to a small positive value, SMOOTHING). Within
    a 1.5 mm window the profiles hold only as averages over realisations
    (seeds): the largest structures are wider than the window. The envelopes
    are C² cubic splines in ξ = ln(1 + y⁺), so the velocity is C¹ and RK4 keeps
    its order.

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
        single_precision: bool = True,
    ) -> None:
        if not (re_tau > 0 and half_height_um > 0 and nu_m2_s > 0 and modes_per_axis >= 1):
            raise ParameterError("channel flow needs re_tau, half_height_um, nu_m2_s > 0 and modes_per_axis ≥ 1")
        self.re_tau = float(re_tau)
        self.half_height_um = float(half_height_um)
        self.nu_um2_s = float(nu_m2_s) * 1e12
        self.wall_z_um = float(wall_z_um)
        rng = np.random.default_rng(int(seed))
        xi = np.linspace(0.0, math.log1p(RMS_FIT_Y_PLUS_MAX), _ENVELOPE_NODES)
        windows = _windows(xi)
        dtype = np.float32 if single_precision else np.float64
        self.families = [
            _ScaleFamily(rng, int(modes_per_axis), scale,
                         max(MIN_CONVECTION_PLUS, float(mean_velocity_plus(np.array(centre)))), window, xi, dtype)
            for (centre, scale), window in zip(SCALE_FAMILIES, windows)
        ]
        self._xi = xi
        self._mean = CubicTable.fit(float(xi[1] - xi[0]), mean_velocity_plus(np.expm1(xi)))
        # ξ range where each family's window is non-zero (the others need no evaluation there).
        self._active = [(float(xi[w > 0].min()) if w[0] == 0 else -np.inf,
                         float(xi[w > 0].max()) if w[-1] == 0 else np.inf) for w in windows]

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
    def fluctuations_plus(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, t: float) -> np.ndarray:
        """(u', v', w')⁺ (N, 3) in the wall frame at wall-unit x, y (from the wall), z and t⁺; 0 for y ≤ 0."""
        out = np.zeros((len(x), 3))
        xi = np.log1p(np.maximum(y, 0.0))
        for family, (low, high) in zip(self.families, self._active):
            index = np.flatnonzero((y > 0.0) & (xi > low) & (xi < high))
            if index.size:
                family.add_velocity_plus(x[index] - family.convection_plus * t, y[index], z[index], index, out)
        return out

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
        out[:, 0] = self._mean(np.log1p(np.maximum(y, 0.0)))[0][:, 0] + fluct[:, 0]
        out[:, 1] = fluct[:, 2]  # spanwise
        out[:, 2] = fluct[:, 1]  # wall-normal
        out *= self.friction_velocity_um_s
        return out
