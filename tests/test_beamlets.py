"""Beamlet layouts (issue 11): tilted and finite beamlets, crossing families, their truth, samples and bad input."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from bench.store import datasets as dataset_store
from bench.store import loading
from bench.simulation.beamlets import BeamletArray, sigma_um
from bench.cli import main
from bench.core.errors import ParameterError
from bench.simulation.flows import PoiseuilleFlow
from bench.core.problem import Beamlet, EvalGrid
from bench.core.registry import default_registry
from bench.simulation.synthesis import SynthesisParams, SyntheticCase, ground_truth, warn_leaving_beamlets

TILT, AZIMUTH, LENGTH = 10.0, 30.0, 1000.0
SMALL = {"grid": 16, "batch_points": 5000, "max_points": 5000}


@pytest.fixture(scope="module")
def tilted() -> BeamletArray:
    """One beamlet tilted 10° towards azimuth 30°, 1000 µm long, its axis through (50, −40, 100) µm."""
    return BeamletArray.grid(columns=1, rows=1, tilt_deg=TILT, azimuth_deg=AZIMUTH, length_um=LENGTH,
                             centre_um=(50.0, -40.0, 100.0))


def test_beamlet_axis_and_extent(tilted):
    (b,) = tilted.beamlets
    half_z = 0.5 * LENGTH * math.cos(math.radians(TILT))
    assert b.z_range_um == pytest.approx((100.0 - half_z, 100.0 + half_z)) and b.length_um == pytest.approx(LENGTH)
    lateral = 400.0 * math.tan(math.radians(TILT))  # 400 µm above the anchor
    x, y = b.centre_um(500.0)
    assert (x, y) == pytest.approx((50.0 + lateral * math.cos(math.radians(AZIMUTH)),
                                    -40.0 + lateral * math.sin(math.radians(AZIMUTH))))
    xs, ys = b.centre_um(np.array([100.0, 500.0]))
    assert xs[0] == pytest.approx(50.0) and ys[1] == pytest.approx(y)
    # Old meta.json entries (x, y, FWHM) still load, and a JSON list becomes a tuple.
    assert Beamlet(1.0, 2.0, 90.0).centre_um(300.0) == (1.0, 2.0)
    assert Beamlet(**json.loads(json.dumps({"x_um": 0.0, "y_um": 0.0, "z_range_um": [-1.0, 1.0]}))).z_range_um \
        == (-1.0, 1.0)


def test_truth_of_a_tilted_finite_beamlet_follows_its_axis(tilted):
    """Per z-slice the truth's centroid is on the axis; a line fit recovers tilt and azimuth; nothing past the ends."""
    (b,) = tilted.beamlets
    grid = EvalGrid((120, 120, 120), ((-250.0, 350.0), (-300.0, 300.0), (-600.0, 800.0)))
    volume = ground_truth(tilted, grid).astype(np.float64)
    x, y, z = grid.axis_um("x"), grid.axis_um("y"), grid.axis_um("z")
    mass = volume.sum(axis=(1, 2))
    inside = (z > b.z_range_um[0] + 50.0) & (z < b.z_range_um[1] - 50.0)
    cx = (volume.sum(axis=1) @ x)[inside] / mass[inside]
    cy = (volume.sum(axis=2) @ y)[inside] / mass[inside]
    ax, ay = b.centre_um(z[inside])
    np.testing.assert_allclose(cx, ax, atol=0.5)
    np.testing.assert_allclose(cy, ay, atol=0.5)
    slope_x, slope_y = np.polyfit(z[inside], cx, 1)[0], np.polyfit(z[inside], cy, 1)[0]
    assert math.degrees(math.atan(math.hypot(slope_x, slope_y))) == pytest.approx(TILT, abs=0.05)
    assert math.degrees(math.atan2(slope_y, slope_x)) == pytest.approx(AZIMUTH, abs=0.3)
    # The end faces are normal to the axis: past them by more than 3σ·sin(tilt) the slices are empty.
    margin = 3.0 * sigma_um(b) * math.sin(math.radians(TILT)) + grid.spacing_um[2]
    assert mass[(z < b.z_range_um[0] - margin) | (z > b.z_range_um[1] + margin)].max() < 1e-5 * mass.max()
    assert volume.max() == pytest.approx(1.0, abs=2e-3)


def test_samples_are_distributed_as_the_intensity(tilted):
    """Monte Carlo points: uniform along the axis between the ends, Gaussian (σ) across it."""
    (b,) = tilted.beamlets
    points = tilted.sample(b, 200_000, np.random.default_rng(0))
    d = b.direction
    expected = LENGTH**2 / 12.0 * np.outer(d, d) + sigma_um(b) ** 2 * (np.eye(3) - np.outer(d, d))
    np.testing.assert_allclose(points.mean(axis=0), [50.0, -40.0, 100.0], atol=2.0)
    np.testing.assert_allclose(np.cov(points.T), expected, atol=0.02 * sigma_um(b) ** 2 + 0.01 * expected.max())
    along = (points - [50.0, -40.0, 100.0]) @ d
    assert along.min() >= -LENGTH / 2 and along.max() <= LENGTH / 2
    assert tilted.intensity(points).min() > 0  # every sample lies where E₀ > 0


def test_volume_is_the_integral_of_the_intensity(tilted):
    grid = EvalGrid((140, 60, 60), ((-150.0, 250.0), (-240.0, 160.0), (-500.0, 700.0)))
    volume = ground_truth(tilted, grid).astype(np.float64)
    assert volume.sum() * np.prod(grid.spacing_um) == pytest.approx(tilted.volume_um3(tilted.beamlets[0]),
                                                                    rel=0.01)


def test_crossing_layout_meets_at_point_like_crossings():
    """Two families at ±15° to z, 1400 µm long, cross at their common anchors (grid MTV)."""
    layout = {"beamlet_layout": "crossing", "beamlet_tilt_deg": -15.0, "crossing_angle_deg": 30.0,
              "beamlet_length_um": 1400.0}
    params = SynthesisParams(**layout)
    beamlets = params.beamlet_array()
    assert len(beamlets.beamlets) == 12 and {b.tilt_deg for b in beamlets.beamlets} == {-15.0, 15.0}
    crossings = params.crossings_um()
    anchors = np.array([[b.x_um, b.y_um, 0.0] for b in beamlets.beamlets[:6]])
    np.testing.assert_allclose(crossings[np.lexsort(crossings.T[::-1])], anchors[np.lexsort(anchors.T[::-1])],
                               atol=1e-9)
    # The truth adds up at a crossing, and the overlap (E > 1.2) is a bounded blob around it.
    grid = EvalGrid((101, 41, 41), ((377.0, 623.0), (127.0, 373.0), (-505.0, 505.0)))  # a voxel at (500, 250, 0)
    volume = ground_truth(beamlets, grid)
    assert volume.max() == pytest.approx(2.0, abs=0.01)
    overlap = np.argwhere(volume > 1.2)
    z = grid.axis_um("z")[overlap[:, 0]]
    assert abs(z.mean()) < grid.spacing_um[2] and np.ptp(z) < 2 * 90.0 / math.tan(math.radians(15.0))
    # Two columns, the second family shifted by half a spacing: crossings at z = ±250 µm / (2 tan 15°).
    shifted = SynthesisParams(**layout, beamlet_columns=2, beamlet_centre_x_um=-125.0, crossing_shift_um=250.0)
    depths = np.sort(shifted.crossings_um()[:, 2])
    np.testing.assert_allclose(depths, np.repeat([-250.0, 250.0], [4, 2]) / (2 * math.tan(math.radians(15.0))))


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"beamlet_tilt_deg": 90.0}, r"must lie in \(−90°, 90°\)"),
        ({"beamlet_length_um": 2000.0}, r"give beamlet_length_um ≤ 1800"),
        ({"beamlet_tilt_deg": 20.0}, r"give beamlet_length_um ≤ 1567"),
        ({"beamlet_centre_x_um": 900.0}, r"outside the volume.*beamlet_centre"),
        ({"beamlet_layout": "grid"}, r"use one of parallel, crossing"),
        ({"beamlet_layout": "crossing", "crossing_angle_deg": 0.0}, r"0 < \|crossing_angle_deg\| < 180"),
        ({"beamlet_layout": "crossing", "crossing_angle_deg": 5.0, "crossing_shift_um": 100.0,
          "beamlet_length_um": 1000.0},
         r"never meet inside the volume"),
    ],
)
def test_bad_layouts_raise_one_clear_line(overrides, message):
    with pytest.raises(ParameterError, match=message) as caught:
        SynthesisParams(**overrides)
    assert "\n" not in str(caught.value)


@pytest.mark.parametrize("times", [(0.0, 0.2, 0.1), (0.0, 0.1, 0.1)])
def test_unsorted_or_repeated_instants_raise(times):
    plugin = default_registry().get("datasets", "poiseuille")
    with pytest.raises(ParameterError, match="increase strictly; sort them and drop repeats"):
        plugin().case(plugin.make_params("quick", {"times_s": times}))


def test_bad_layout_on_the_command_line_exits_2(tmp_path, capsys):
    assert main(["datasets", "build", "tilted", "--out", str(tmp_path), "--set", "beamlet_length_um=5000"]) == 2
    err = capsys.readouterr().err.strip()
    assert "beamlet_length_um ≤" in err and len(err.splitlines()) == 1


def test_a_beamlet_leaving_the_volume_is_warned_with_its_instant():
    params = SynthesisParams()
    case = SyntheticCase(params, (0.0, 0.1, 0.6), PoiseuilleFlow(), 0.1)  # 40 µm, then 240 µm on the centreline
    assert case.leaving_beamlets(0.1) == []
    with pytest.warns(UserWarning) as record:
        warn_leaving_beamlets(case, 2, "poiseuille")
    messages = [str(w.message) for w in record]
    assert len(messages) == 2  # the +x column, both rows
    assert messages[0].startswith("poiseuille t2: beamlet 2 (at x = 500, y = -250 µm at t = 0) leaves the volume")


def test_tilted_crossing_dataset_records_beamlets_and_crossings(tmp_path):
    overrides = {**SMALL, "beamlet_layout": "crossing", "crossing_angle_deg": 10.0}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no beamlet leaves the volume
        path = dataset_store.ensure_dataset("tilted", root=tmp_path, overrides=overrides, progress=False)
    meta = json.loads((path / "meta.json").read_text())
    assert len(meta["beamlets"]) == 12 and meta["beamlets"][0]["tilt_deg"] == 10.0
    assert meta["beamlets"][6]["tilt_deg"] == 20.0
    assert len(meta["crossings_um"]) == 6 and all(len(c) == 3 for c in meta["crossings_um"])
    truth = loading.load_truth(path)
    assert truth.beamlets[0].z_range_um == tuple(meta["beamlets"][0]["z_range_um"])
    assert truth.z_range_um == pytest.approx((-492.4, 492.4), abs=0.1)
    assert not np.array_equal(truth.volumes[0], truth.volumes[1])
