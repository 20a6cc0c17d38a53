"""Velocity by cross-correlation: known shifts, the Poiseuille profile, sign convention."""

import numpy as np
import pytest

from bench.errors import ParameterError
from bench.problem import Beamlet, EvalGrid
from bench.velocity import CorrelationSettings, beamlet_displacements, match_window, velocity_errors

SIGMA_UM = 90.0 / 2.3548
GRID = EvalGrid((16, 96, 96), ((-768.0, 768.0), (-768.0, 768.0), (-900.0, 900.0)))  # 16 µm lateral
BEAMLETS = (Beamlet(-250.0, 0.0), Beamlet(250.0, 0.0))


def _beamlet_volume(shift_x_um) -> np.ndarray:
    """Gaussian beamlets displaced along x by ``shift_x_um(z)`` µm."""
    pts = GRID.points_um()
    volume = np.zeros(GRID.shape)
    for b in BEAMLETS:
        dx = pts[..., 0] - b.x_um - shift_x_um(pts[..., 2])
        dy = pts[..., 1] - b.y_um
        volume += np.exp(-(dx**2 + dy**2) / (2 * SIGMA_UM**2))
    return volume.astype(np.float32)


def test_known_subvoxel_shift_is_recovered_to_005_voxel():
    dx_vox = 3.3
    pitch = GRID.spacing_um[0]
    t0 = _beamlet_volume(lambda z: 0 * z)
    t1 = _beamlet_volume(lambda z: dx_vox * pitch + 0 * z)
    table = beamlet_displacements(t0, t1, GRID, BEAMLETS, dt_s=1.0)
    assert table["valid"].all()
    assert np.abs(table["dx_um"] / pitch - dx_vox).max() < 0.05
    assert np.abs(table["dy_um"] / pitch).max() < 0.05


def test_sign_convention_positive_x_and_negative_y():
    rng = np.random.default_rng(0)
    image = rng.random((60, 60)).astype(np.float32)
    from scipy.ndimage import gaussian_filter, shift

    image = gaussian_filter(image, 2)
    moved = shift(image, (-2.0, 3.0), order=3, mode="wrap")  # rows −2 (−y), columns +3 (+x)
    m = match_window(image, moved, (30, 30), 10, 6)
    assert m.dx_vox == pytest.approx(3.0, abs=0.1) and m.dy_vox == pytest.approx(-2.0, abs=0.1)


def test_poiseuille_pair_gives_parabolic_profile():
    u_max, height, dt = 400.0, 1800.0, 0.1  # µm/s, µm, s

    def u(z):
        return u_max * (1 - (2 * z / height) ** 2)

    t0 = _beamlet_volume(lambda z: 0 * z)
    t1 = _beamlet_volume(lambda z: u(z) * dt)

    def truth(points):
        d = np.zeros_like(points)
        d[:, 0] = u(points[:, 2]) * dt
        return d

    table = beamlet_displacements(t0, t1, GRID, BEAMLETS, dt_s=dt, true_displacement_um=truth)
    errors = velocity_errors(table)
    assert errors["velocity_rejected_frac"] == 0
    assert errors["velocity_rms_pct"] < 2.0
    centre = table.loc[(table.z_um.abs() < 60)]
    assert centre["u_um_s"].mean() == pytest.approx(u_max, rel=0.03)


def test_windows_leaving_the_volume_are_clipped_and_flagged():
    t0 = _beamlet_volume(lambda z: 0 * z)
    edge = (Beamlet(-740.0, 700.0),)
    table = beamlet_displacements(t0, t0, GRID, edge, dt_s=1.0)
    assert table["clipped"].all()


def test_empty_volume_is_rejected_not_crashing():
    t0 = _beamlet_volume(lambda z: 0 * z)
    table = beamlet_displacements(t0, np.zeros_like(t0), GRID, BEAMLETS, dt_s=1.0)
    assert not table["valid"].any()


def test_bad_input():
    t0 = _beamlet_volume(lambda z: 0 * z)
    with pytest.raises(ParameterError, match="Δt"):
        beamlet_displacements(t0, t0, GRID, BEAMLETS, dt_s=0.0)
    with pytest.raises(ParameterError):
        CorrelationSettings(window_um=-1)
