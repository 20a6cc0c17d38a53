"""Flows and RK4 advection: analytic solutions, solenoidality, Lee & Moser statistics, gridded cutouts."""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from bench.core.errors import DatasetError
from bench.simulation.channel_turbulence import SyntheticChannelFlow, mean_velocity_plus
from bench.simulation.flows import GriddedFlow, PoiseuilleFlow, advect, rk4_steps

# The shared reference data sit beside the checkout (../shared/data); FIMIC_BENCH_SHARED names another place.
_SHARED_CANDIDATES = [Path(p) for p in (os.environ.get("FIMIC_BENCH_SHARED"),) if p] + [
    Path(__file__).resolve().parents[2] / "shared", Path("/work/shared")]
LEE_MOSER = next((c / "data" / "lee_moser_5200" for c in _SHARED_CANDIDATES
                  if (c / "data" / "lee_moser_5200").is_dir()), _SHARED_CANDIDATES[0] / "data" / "lee_moser_5200")


class SolidBodyRotation:
    """u = Ω ẑ × r: particles turn by Ω t about the z axis (exact solution)."""

    omega = 2.0  # rad/s

    def velocity_um_s(self, points_um: np.ndarray, t_s: float) -> np.ndarray:
        p = np.asarray(points_um)
        return np.column_stack([-self.omega * p[:, 1], self.omega * p[:, 0], np.zeros(len(p))])


def _rotated(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.column_stack([c * points[:, 0] - s * points[:, 1], s * points[:, 0] + c * points[:, 1], points[:, 2]])


def test_rk4_is_fourth_order_on_solid_body_rotation():
    points = np.array([[100.0, 0.0, 5.0], [0.0, -300.0, 1.0]])
    exact = _rotated(points, SolidBodyRotation.omega * 1.0)
    errors = [np.abs(advect(SolidBodyRotation(), points, 0.0, 1.0, max_step_s=1.0 / n) - exact).max()
              for n in (8, 16)]
    assert 14.0 < errors[0] / errors[1] < 18.0  # 2⁴ = 16
    assert errors[1] < 1e-5 * 300.0  # relative to the radius


def test_rk4_step_count_is_exact_for_the_thesis_step():
    assert rk4_steps(0.026, 0.00325) == 8
    assert rk4_steps(-0.1, 0.1) == 1


def test_poiseuille_displacement_is_u_of_z_times_t():
    flow = PoiseuilleFlow()
    z = np.linspace(-900.0, 900.0, 13)
    points = np.column_stack([np.full_like(z, 7.0), np.full_like(z, -250.0), z])
    moved = advect(flow, points, 0.0, 0.1, max_step_s=0.1)
    np.testing.assert_allclose(moved[:, 0] - 7.0, 400.0 * (1 - (2 * z / 1800.0) ** 2) * 0.1, atol=1e-9)
    np.testing.assert_array_equal(moved[:, 1:], points[:, 1:])
    assert moved[6, 0] - 7.0 == pytest.approx(40.0)  # centreline: 0.4 mm/s × 0.1 s


@pytest.fixture(scope="module")
def channel() -> SyntheticChannelFlow:
    return SyntheticChannelFlow(seed=3)


def _box_points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-700, 700, n), rng.uniform(-700, 700, n), rng.uniform(-880, 880, n)])


@pytest.mark.parametrize("flow_kind", ["channel", "poiseuille"])
def test_backward_advection_inverts_forward(flow_kind, channel):
    flow = channel if flow_kind == "channel" else PoiseuilleFlow()
    t1 = 0.013 * channel.convective_time_s if flow_kind == "channel" else 0.1
    step = 0.00325 * channel.convective_time_s if flow_kind == "channel" else 0.0125
    points = _box_points(500)
    forward = advect(flow, points, 0.0, t1, max_step_s=step)
    back = advect(flow, forward, t1, 0.0, max_step_s=step)
    assert np.abs(forward - points).max() > 10.0  # it really moved
    assert np.abs(back - points).max() < 1e-3  # µm


def _divergence(flow, points: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference divergence and Frobenius norm of ∇u, 1/s."""
    grad = np.empty((len(points), 3, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        grad[:, :, j] = (flow.velocity_um_s(points + e, 0.0) - flow.velocity_um_s(points - e, 0.0)) / (2 * h)
    return np.trace(grad, axis1=1, axis2=2), np.linalg.norm(grad, axis=(1, 2))


class _RescaledVelocity:
    """The non-solenoidal alternative: velocity fluctuations times a y-dependent factor."""

    def __init__(self, channel: SyntheticChannelFlow) -> None:
        self.channel = channel

    def velocity_um_s(self, points_um, t_s):
        u = self.channel.velocity_um_s(points_um, t_s)
        y_plus = (points_um[:, 2] + 900.0) / self.channel.viscous_length_um
        mean = mean_velocity_plus(y_plus) * self.channel.friction_velocity_um_s
        factor = (1.0 + points_um[:, 2] / 900.0)[:, None]
        fluct = u - np.column_stack([mean, np.zeros((len(u), 2))])
        return fluct * factor + np.column_stack([mean, np.zeros((len(u), 2))])


def test_channel_flow_is_divergence_free(channel):
    points = _box_points(400, seed=1)
    exact = SyntheticChannelFlow(seed=3, single_precision=False)
    div, grad = _divergence(exact, points, h=1e-3)
    # Relative to the local velocity gradient, the divergence is rounding noise.
    assert np.max(np.abs(div) / grad) < 1e-6
    div32, grad32 = _divergence(channel, points, h=0.5)
    assert np.max(np.abs(div32) / grad32) < 1e-3  # float32 trigonometry: ~1e-6 relative velocity error
    bad, bad_grad = _divergence(_RescaledVelocity(exact), points, h=1e-3)
    assert np.median(np.abs(bad) / bad_grad) > 1e-3  # the test detects a non-solenoidal field


def test_channel_rk4_converges_at_the_thesis_step(channel):
    """The velocity is C¹ (C² envelopes): 4 thesis steps to t₁ agree with 32 within 0.02 µm."""
    t1 = 0.013 * channel.convective_time_s
    points = _box_points(2000, seed=4)
    fine = advect(channel, points, 0.0, t1, max_step_s=t1 / 32)
    thesis = advect(channel, points, 0.0, t1, max_step_s=0.00325 * channel.convective_time_s)
    assert np.abs(fine - points).max() > 50.0
    assert np.abs(thesis - fine).max() < 0.02


def _lee_moser():
    """y⁺ and U⁺ of the mean profile; y⁺, the rms (u', v', w')⁺ and u'v'⁺ of the stress profile."""
    if not LEE_MOSER.is_dir():
        pytest.skip(f"Lee & Moser reference data not found at {LEE_MOSER}")
    mean = np.loadtxt(LEE_MOSER / "LM_Channel_5200_mean_prof.dat", comments="%")
    stats = np.loadtxt(LEE_MOSER / "LM_Channel_Retau5200_stats.txt")
    return mean[:, 1], mean[:, 2], stats[:, 0], np.sqrt(stats[:, [12, 16, 20]].clip(0)), stats[:, 13]


def _plane(channel: SyntheticChannelFlow, y_plus: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """Velocity (n, 3) in u_τ units, wall frame (u, v, w), at random points of the plane y⁺, 200 mm × 200 mm.

    The plane holds ≥ 14 of the longest wavelengths (λx⁺ = 8000, 14 mm).
    """
    points = np.column_stack([rng.uniform(0, 2e5, n), rng.uniform(0, 2e5, n),
                              np.full(n, channel.wall_z_um + y_plus * channel.viscous_length_um)])
    u = channel.velocity_um_s(points, 0.0) / channel.friction_velocity_um_s
    return u[:, [0, 2, 1]]  # z is wall-normal


def test_channel_statistics_follow_lee_moser(channel):
    y_mean, u_mean, y_stats, rms, uv = _lee_moser()
    rng = np.random.default_rng(5)
    for y_plus in np.geomspace(1.0, 1000.0, 10):
        u = _plane(channel, y_plus, 20_000, rng)
        fluct = u - u.mean(axis=0)
        # Mean within 1.5 % (Reichardt fit), rms within 3 % (fits + sampling) for 1 ≤ y⁺ ≤ 1000.
        assert u[:, 0].mean() == pytest.approx(np.interp(y_plus, y_mean, u_mean), rel=0.015), y_plus
        for i, c in enumerate("uvw"):
            assert np.sqrt(np.mean(fluct[:, i] ** 2)) == pytest.approx(np.interp(y_plus, y_stats, rms[:, i]),
                                                                       rel=0.03), (c, y_plus)
        if y_plus >= 5:  # the shear stress: within 10 % where it matters (−u'v'⁺ ≥ 0.14)
            measured = np.mean(fluct[:, 0] * fluct[:, 1])
            assert measured == pytest.approx(np.interp(y_plus, y_stats, uv), rel=0.10), y_plus


def test_channel_shear_stress_peak_matches_lee_moser(channel):
    """The peak of −u'v'⁺ over 20 ≤ y⁺ ≤ 400 is Lee & Moser's 0.956 within 15 %."""
    _, _, y_stats, _, uv = _lee_moser()
    rng = np.random.default_rng(7)
    heights = np.geomspace(20.0, 400.0, 12)
    stress = []
    for y_plus in heights:
        fluct = _plane(channel, y_plus, 20_000, rng)
        fluct -= fluct.mean(axis=0)
        stress.append(-np.mean(fluct[:, 0] * fluct[:, 1]))
    assert -uv.min() == pytest.approx(0.956, abs=0.001)
    assert max(stress) == pytest.approx(0.956, rel=0.15)


def test_channel_rms_in_the_measurement_window_averaged_over_16_seeds():
    """Inside the 1.5 mm window (x, y ∈ [−768, 768] µm) the rms about the mean profile, averaged over
    16 flow seeds, is within 10 % of Lee & Moser (measured: 4 %; one window holds only part of the
    largest structures, so a single seed is off by up to 25 % at y⁺ ≥ 500)."""
    _, _, y_stats, rms, _ = _lee_moser()
    axis = np.linspace(-768.0, 768.0, 40)
    x, y = (a.ravel() for a in np.meshgrid(axis, axis))
    heights = np.array([2.0, 10.0, 50.0, 200.0, 1000.0])
    mean_square = np.zeros((len(heights), 3))
    for seed in range(16):
        channel = SyntheticChannelFlow(seed=seed)
        for i, y_plus in enumerate(heights):
            points = np.column_stack([x, y, np.full(x.size, -900.0 + y_plus * channel.viscous_length_um)])
            u = channel.velocity_um_s(points, 0.0)[:, [0, 2, 1]] / channel.friction_velocity_um_s
            u[:, 0] -= mean_velocity_plus(np.array(y_plus))
            mean_square[i] += np.mean(u**2, axis=0) / 16
    reference = np.array([[np.interp(h, y_stats, rms[:, i]) for i in range(3)] for h in heights])
    np.testing.assert_allclose(np.sqrt(mean_square), reference, rtol=0.10)


def _spanwise_correlation_length(channel: SyntheticChannelFlow, y_plus: float) -> float:
    """First zero of the spanwise autocorrelation of v', wall units, over 40 streamwise lines."""
    lags = np.arange(0.0, 3000.0, 5.0)
    rng = np.random.default_rng(2)
    product = np.zeros_like(lags)
    for x0, y0 in rng.uniform(0, 1e5, (40, 2)):
        line = np.column_stack([np.full(lags.size + 600, x0), y0 + np.arange(lags.size + 600) * 5.0,
                                np.full(lags.size + 600, 0.0)]) * channel.viscous_length_um
        line[:, 2] = channel.wall_z_um + y_plus * channel.viscous_length_um
        v = channel.velocity_um_s(line, 0.0)[:, 2]
        product += [np.mean(v[: 600] * v[k : k + 600]) for k in range(lags.size)]
    return float(lags[np.argmax(product <= 0)])


def test_channel_structures_grow_with_wall_distance(channel):
    near, log_layer, outer = (_spanwise_correlation_length(channel, y) for y in (15.0, 150.0, 1000.0))
    assert near < log_layer < outer
    assert outer > 2.0 * near


def test_channel_scales_follow_the_thesis_mapping(channel):
    assert channel.viscous_length_um == pytest.approx(9000.0 / 5200.0)  # 1.73 µm (thesis Table 3.3: 1.74)
    assert channel.bulk_velocity_um_s / channel.friction_velocity_um_s == pytest.approx(24.10, abs=0.01)
    # Water: u_τ = ν/δ_ν = 0.578 m/s, δ/U_b = 0.646 ms.
    assert channel.convective_time_s == pytest.approx(6.46e-4, rel=1e-3)
    y_plus = np.array([0.05, 0.5])
    np.testing.assert_allclose(mean_velocity_plus(y_plus), y_plus, rtol=0.02)  # viscous sublayer U⁺ = y⁺
    wall = np.array([[0.0, 0.0, -900.0 - 1e-9], [10.0, 20.0, -950.0]])
    np.testing.assert_array_equal(channel.velocity_um_s(wall, 0.0), 0.0)  # no slip, nothing below the wall


def _linear_cutout(time_resolved: bool):
    x = np.linspace(-1000.0, 1000.0, 6)
    y = np.linspace(-800.0, 800.0, 5)
    z = np.linspace(-950.0, 950.0, 4)
    t = np.array([0.0, 0.5, 1.0])
    tt, zz, yy, xx = np.meshgrid(t, z, y, x, indexing="ij")
    fields = (3.0 + 0.5 * xx - 0.2 * zz + 7.0 * tt, -0.1 * yy + 2.0 * tt, 0.3 * xx + 0.05 * yy)
    if not time_resolved:
        fields = tuple(f[0] for f in fields)
    arrays = {"x": x, "y": y, "z": z, "u": fields[0], "v": fields[1], "w": fields[2]}
    if time_resolved:
        arrays["t"] = t
    return arrays


def _linear_truth(points: np.ndarray, t: float) -> np.ndarray:
    x, y, z = points.T
    return np.column_stack([3.0 + 0.5 * x - 0.2 * z + 7.0 * t, -0.1 * y + 2.0 * t, 0.3 * x + 0.05 * y])


@pytest.mark.parametrize("suffix", [".npz", ".h5"])
@pytest.mark.parametrize("time_resolved", [False, True])
def test_gridded_flow_round_trip(tmp_path, suffix, time_resolved):
    arrays = _linear_cutout(time_resolved)
    path = tmp_path / f"cutout{suffix}"
    if suffix == ".npz":
        np.savez(path, **arrays)
    else:
        with h5py.File(path, "w") as f:
            for k, v in arrays.items():
                f[k] = v
    flow = GriddedFlow.load(path)
    points = _box_points(200, seed=2) * 0.9
    t = 0.3 if time_resolved else 0.0
    np.testing.assert_allclose(flow.velocity_um_s(points, t), _linear_truth(points, t), atol=1e-9)


def test_gridded_flow_errors(tmp_path):
    arrays = _linear_cutout(False)
    with pytest.raises(DatasetError, match="does not exist"):
        GriddedFlow.load(tmp_path / "missing.npz")
    missing = {k: v for k, v in arrays.items() if k != "w"}
    np.savez(tmp_path / "missing_w.npz", **missing)
    with pytest.raises(DatasetError, match=r"lacks array\(s\) \['w'\]"):
        GriddedFlow.load(tmp_path / "missing_w.npz")
    np.savez(tmp_path / "transposed.npz", **{**arrays, "u": arrays["u"].transpose(2, 1, 0)})
    with pytest.raises(DatasetError, match=r"'u' has shape \(6, 5, 4\); expected \(4, 5, 6\)"):
        GriddedFlow.load(tmp_path / "transposed.npz")
    np.savez(tmp_path / "decreasing.npz", **{**arrays, "x": arrays["x"][::-1]})
    with pytest.raises(DatasetError, match="strictly increasing"):
        GriddedFlow.load(tmp_path / "decreasing.npz")
    (tmp_path / "garbage.npz").write_bytes(b"not a zip file")
    with pytest.raises(DatasetError, match="not a readable"):
        GriddedFlow.load(tmp_path / "garbage.npz")
    (tmp_path / "cutout.csv").write_text("x,y\n")
    with pytest.raises(DatasetError, match="use a .npz or .h5"):
        GriddedFlow.load(tmp_path / "cutout.csv")
    flow = GriddedFlow(**{k: arrays[k] for k in ("u", "v", "w")}, x_um=arrays["x"], y_um=arrays["y"],
                       z_um=arrays["z"])
    with pytest.raises(DatasetError, match="outside the cutout"):
        flow.velocity_um_s(np.array([[0.0, 0.0, 2000.0]]), 0.0)
