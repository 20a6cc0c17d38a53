"""Velocity by cross-correlation: known shifts, edges, grid independence, beamlet presence, dense beamlets."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter, shift

from bench.core.errors import ParameterError
from bench.core.problem import Beamlet, EvalGrid
from bench.core.correlation import CorrelationSettings, beamlet_displacements, match_window
from bench.scoring.velocity import velocity_errors

FWHM_UM = 90.0
SIGMA_UM = FWHM_UM / 2.3548
BOUNDS = ((-768.0, 768.0), (-768.0, 768.0), (-900.0, 900.0))
GRID = EvalGrid((16, 96, 96), BOUNDS)  # 16 µm lateral
BEAMLETS = (Beamlet(-250.0, 0.0), Beamlet(250.0, 0.0))
ARRAY_500 = tuple(Beamlet(x, y) for y in (-250.0, 250.0) for x in (-500.0, 0.0, 500.0))  # thesis 3 × 2


def _grid(pitch_um: float, nz: int = 8) -> EvalGrid:
    n = int(round(1536 / pitch_um))
    return EvalGrid((nz, n, n), BOUNDS)


def _volume(grid, beamlets, shift_um=lambda z: (0 * z, 0 * z), z_half_length_um=np.inf) -> np.ndarray:
    """Gaussian beamlets over |z| ≤ ``z_half_length_um``, moved by ``shift_um(z) -> (dx, dy)`` µm."""
    x, y, z = grid.axis_um("x"), grid.axis_um("y"), grid.axis_um("z")
    dx, dy = (np.broadcast_to(s, z.shape) for s in shift_um(z))
    volume = np.zeros(grid.shape)
    for b in beamlets:
        gx = np.exp(-((x[None, :] - b.x_um - dx[:, None]) ** 2) / (2 * SIGMA_UM**2))
        gy = np.exp(-((y[None, :] - b.y_um - dy[:, None]) ** 2) / (2 * SIGMA_UM**2))
        volume += gy[:, :, None] * gx[:, None, :]
    volume[np.abs(z) > z_half_length_um] = 0
    return volume.astype(np.float32)


def _uniform_truth(dx_um, dy_um=0.0):
    def truth(points):
        d = np.zeros_like(points)
        d[:, 0], d[:, 1] = dx_um, dy_um
        return d
    return truth


def test_known_subvoxel_shift_is_recovered_to_005_voxel():
    dx_vox = 3.3
    pitch = GRID.spacing_um[0]
    t0 = _volume(GRID, BEAMLETS)
    t1 = _volume(GRID, BEAMLETS, lambda z: (dx_vox * pitch + 0 * z, 0 * z))
    table = beamlet_displacements(t0, t1, GRID, BEAMLETS, dt_s=1.0)
    assert table["valid"].all() and table["has_beamlet"].all()
    assert np.abs(table["dx_um"] / pitch - dx_vox).max() < 0.05
    assert np.abs(table["dy_um"] / pitch).max() < 0.05


def test_sign_convention_positive_x_and_negative_y():
    rng = np.random.default_rng(0)
    image = gaussian_filter(rng.random((60, 60)).astype(np.float32), 2)
    moved = shift(image, (-2.0, 3.0), order=3, mode="wrap")  # rows −2 (−y), columns +3 (+x)
    m = match_window(image, moved, (30, 30), 21, 6)
    assert m.dx_vox == pytest.approx(3.0, abs=0.1) and m.dy_vox == pytest.approx(-2.0, abs=0.1)


def test_masked_correlation_is_opencv_ccoeff_normed_inside_the_slice():
    import cv2

    from bench.core.correlation import _masked_normed_correlation

    rng = np.random.default_rng(2)
    search = gaussian_filter(rng.random((50, 50)), 2).astype(np.float32)
    template = search[12:32, 15:35].copy()
    ones_s, ones_t = np.ones_like(search), np.ones_like(template)
    expected = cv2.matchTemplate(search, template, cv2.TM_CCOEFF_NORMED)
    np.testing.assert_allclose(_masked_normed_correlation(search, ones_s, template, ones_t), expected, atol=1e-4)


def test_poiseuille_pair_gives_parabolic_profile():
    u_max, height, dt = 400.0, 1800.0, 0.1  # µm/s, µm, s

    def u(z):
        return u_max * (1 - (2 * z / height) ** 2)

    t0 = _volume(GRID, BEAMLETS)
    t1 = _volume(GRID, BEAMLETS, lambda z: (u(z) * dt, 0 * z))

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


def test_shift_beyond_the_old_margin_at_the_volume_edge_is_recovered():
    """250 µm along +x takes the x = +500 µm beamlets to 18 µm from the edge: no clipping, no rejection."""
    grid = _grid(24.0)
    t0 = _volume(grid, ARRAY_500)
    t1 = _volume(grid, ARRAY_500, lambda z: (250.0 + 0 * z, -30.0 + 0 * z))
    table = beamlet_displacements(t0, t1, grid, ARRAY_500, dt_s=1.0, true_displacement_um=_uniform_truth(250.0, -30.0))
    assert table["valid"].all()
    assert np.abs(table["dx_um"] - 250.0).max() < 0.1 * 24
    assert np.abs(table["dy_um"] + 30.0).max() < 0.1 * 24
    assert velocity_errors(table)["velocity_rejected_frac"] == 0


@pytest.mark.parametrize("pitch_um", [24.0, 6.0])
def test_same_pair_is_valid_and_accurate_on_a_coarse_and_a_fine_grid(pitch_um):
    """The peak-ratio neighbourhood is a FWHM on any grid, so the 6 µm grid rejects nothing either."""
    grid = _grid(pitch_um)

    def moved(z):
        return 40.0 * (1 - (z / 900) ** 2) + 120.0, 10.0 + 0 * z

    t0 = _volume(grid, ARRAY_500)
    t1 = _volume(grid, ARRAY_500, moved)

    def truth(points):
        d = np.zeros_like(points)
        d[:, 0], d[:, 1] = moved(points[:, 2])
        return d

    table = beamlet_displacements(t0, t1, grid, ARRAY_500, dt_s=1.0, true_displacement_um=truth)
    assert table["valid"].all()
    assert table["peak_ratio"].min() > 2
    assert np.abs(table["dx_um"] - table["true_dx_um"]).max() < 0.5
    assert np.abs(table["dy_um"] - table["true_dy_um"]).max() < 0.5


def test_slices_without_the_beamlet_are_not_scored():
    """Short beamlets (|z| ≤ 450 µm): slices beyond their ends hold only clutter, which must not count."""
    grid = _grid(24.0, nz=16)  # slice centres every 112.5 µm
    truth_t0 = _volume(grid, ARRAY_500, z_half_length_um=450.0)
    rng = np.random.default_rng(1)
    clutter = gaussian_filter(rng.random(grid.shape), (0, 3, 3)).astype(np.float32)
    clutter /= clutter.max()
    beyond = np.abs(grid.axis_um("z")) > 450.0
    t0, t1 = truth_t0.copy(), _volume(grid, ARRAY_500, lambda z: (60.0 + 0 * z, 0 * z), z_half_length_um=450.0)
    t0[beyond], t1[beyond] = clutter[beyond], np.roll(clutter, 7, axis=2)[beyond]

    table = beamlet_displacements(t0, t1, grid, ARRAY_500, dt_s=1.0, true_displacement_um=_uniform_truth(60.0),
                                  truth_t0=truth_t0)
    present = table.groupby("z_um")["has_beamlet"].all()
    assert (present.to_numpy() == ~beyond).all()
    errors = velocity_errors(table)
    assert errors["velocity_scored_slices"] == len(ARRAY_500) * int((~beyond).sum())
    assert errors["velocity_rejected_frac"] == 0 and errors["velocity_rms_pct"] < 0.5
    unscored = velocity_errors(beamlet_displacements(t0, t1, grid, ARRAY_500, dt_s=1.0,
                                                     true_displacement_um=_uniform_truth(60.0)))
    assert unscored["velocity_scored_slices"] == len(table)
    assert not unscored["velocity_rms_pct"] < 0.5  # the clutter slices would have spoilt the score


def test_beamlets_300_um_apart_are_not_confused():
    """A 3 × 3 grid 300 µm apart: the 384 µm default window is narrowed, no slice is lost to a neighbour."""
    grid = _grid(12.0)
    beamlets = tuple(Beamlet(x, y) for y in (-300.0, 0.0, 300.0) for x in (-300.0, 0.0, 300.0))
    t0 = _volume(grid, beamlets)
    t1 = _volume(grid, beamlets, lambda z: (75.0 * (1 - (z / 900) ** 2) + 20, 0 * z))
    table = beamlet_displacements(t0, t1, grid, beamlets, dt_s=1.0)
    assert table["valid"].all()
    expected = 75.0 * (1 - (table["z_um"] / 900) ** 2) + 20
    assert np.abs(table["dx_um"] - expected).max() < 1.0


def test_empty_volume_is_rejected_not_crashing():
    t0 = _volume(GRID, BEAMLETS)
    table = beamlet_displacements(t0, np.zeros_like(t0), GRID, BEAMLETS, dt_s=1.0,
                                  true_displacement_um=_uniform_truth(0.0))
    assert not table["valid"].any()
    errors = velocity_errors(table)
    assert errors["velocity_rejected_frac"] == 1 and np.isnan(errors["velocity_rms_pct"])
    assert np.isnan(errors["velocity_v_rms_pct"]) and errors["velocity_scored_slices"] == len(table)


def test_bad_input():
    t0 = _volume(GRID, BEAMLETS)
    with pytest.raises(ParameterError, match="Δt"):
        beamlet_displacements(t0, t0, GRID, BEAMLETS, dt_s=0.0)
    with pytest.raises(ParameterError, match="truth_t0"):
        beamlet_displacements(t0, t0, GRID, BEAMLETS, dt_s=1.0, truth_t0=t0[:-1])
    with pytest.raises(ParameterError, match="true displacement"):
        velocity_errors(beamlet_displacements(t0, t0, GRID, BEAMLETS, dt_s=1.0))


@pytest.mark.parametrize("bad", [
    {"window_um": -1.0}, {"window_um": 0.0}, {"peak_exclusion_fwhm": 0.0},
    {"search_radius_fwhm": 1.0, "peak_exclusion_fwhm": 1.0}, {"coarse_pitch_fwhm": 0.0},
    {"min_peak_ratio": 0.9}, {"min_peak": 1.5}, {"min_peak": -0.1},
])
def test_bad_settings_raise_parameter_error(bad):
    with pytest.raises(ParameterError, match="velocity"):
        CorrelationSettings(**bad)
