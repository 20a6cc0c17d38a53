"""FIMic geometry: lens lattice, tilt angles, projection and rays, calibration CSV."""

import math
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from bench.cli import main
from bench.core.errors import CalibrationError
from bench.core.geometry import FIMicGeometry, parse_views


@pytest.fixture(scope="module")
def geometry() -> FIMicGeometry:
    return FIMicGeometry.default()


def _angle_deg(a, b) -> float:
    return math.degrees(math.acos(np.clip(np.dot(a.direction, b.direction), -1, 1)))


def test_lens_count_and_rows(geometry):
    assert len(geometry.views) == 23
    assert len(geometry.used_views) == 19
    rows = pd.Series([round(v.b_y, 3) for v in geometry.views]).value_counts().sort_index()
    assert rows.tolist() == [5, 4, 5, 4, 5]  # all lenses, rows 5-4-5-4-5
    used_rows = pd.Series([round(v.b_y, 3) for v in geometry.used_views]).value_counts().sort_index()
    assert used_rows.tolist() == [3, 4, 5, 4, 3]
    assert geometry.view_numbers == tuple(range(1, 20))


def test_view_10_is_the_centre(geometry):
    centre = geometry.view(10)
    assert centre.a_x == 0 and centre.a_y == 0
    assert centre.b_x == pytest.approx((geometry.sensor_shape[1] - 1) / 2)
    assert centre.b_y == pytest.approx((geometry.sensor_shape[0] - 1) / 2)


def test_neighbouring_views_are_5_74_degrees_apart(geometry):
    used = geometry.used_views
    centre = geometry.view(10)
    pitch_px = 1000 / 2.2  # lens pitch on the sensor
    neighbours = [v for v in used if math.isclose(math.hypot(v.b_x - centre.b_x, v.b_y - centre.b_y), pitch_px)]
    assert len(neighbours) == 6
    assert all(_angle_deg(v, centre) == pytest.approx(5.74, abs=0.05) for v in neighbours)
    # Abbe sine condition: equal steps in sin(θ), so the outer step is slightly wider (5.80°).
    for a in used:
        for b in used:
            if a.number < b.number and math.isclose(math.hypot(a.b_x - b.b_x, a.b_y - b.b_y), pitch_px):
                assert 5.69 < _angle_deg(a, b) < 5.81
    outer = [v for v in used if v.tilt_deg > 10.5]
    assert len(outer) == 6 and all(_angle_deg(v, centre) == pytest.approx(11.5, abs=0.1) for v in outer)
    assert max(v.tilt_deg for v in used) < 11.6


def test_table_4_2_numbering(geometry):
    # Case 2 of Table 4.2 (views 9, 10, 11) is the horizontal line through the centre.
    row = [geometry.view(n) for n in (9, 10, 11)]
    assert len({v.b_y for v in row}) == 1 and row[0].b_x < row[1].b_x < row[2].b_x
    assert parse_views("1-6,9,10,11,13-19") == (1, 2, 3, 4, 5, 6, 9, 10, 11, 13, 14, 15, 16, 17, 18, 19)


@pytest.mark.parametrize("binning", [1, 2, 4])
def test_point_projects_onto_its_own_ray_at_every_depth(geometry, binning):
    g = geometry.binned(binning)
    rng = np.random.default_rng(1)
    for view in g.used_views:
        u, v = rng.uniform(100, 300, 2) / binning + np.array(g.ei_origin(view))
        origin, direction = g.ray(view, u, v)
        for z in np.linspace(-900, 900, 7):
            point = origin + direction * (z / direction[2])
            pu, pv = g.project(point[None], view)
            assert pu[0] == pytest.approx(u, abs=1e-9) and pv[0] == pytest.approx(v, abs=1e-9)


def test_binning_maps_block_centres(geometry):
    g2 = geometry.binned(2)
    point = np.array([[123.0, -45.0, 300.0]])
    for view in geometry.used_views[:3]:
        u1, v1 = geometry.project(point, view)
        u2, v2 = g2.project(point, g2.view(view.number))
        assert u2[0] == pytest.approx((u1[0] - 0.5) / 2) and v2[0] == pytest.approx((v1[0] - 0.5) / 2)
        # EI-local coordinates: binning the full-resolution crop halves them (up to the centre shift).
        e1 = geometry.project_ei(point, view)
        e2 = g2.project_ei(point, g2.view(view.number))
        assert e2[0][0] == pytest.approx((e1[0][0] - 0.5) / 2)


def test_crop_and_bin_image(geometry):
    sensor = np.zeros(geometry.sensor_shape, np.float32)
    view = geometry.view(4)
    point = np.array([[0.0, 0.0, 0.0]])
    u, v = geometry.project(point, view)
    sensor[int(round(v[0])), int(round(u[0]))] = 1.0
    ei = geometry.crop(sensor, view)
    assert ei.shape == (454, 454) and ei.sum() == 1.0
    eu, ev = geometry.project_ei(point, view)
    assert ei[int(round(ev[0])), int(round(eu[0]))] == 1.0
    binned = FIMicGeometry.bin_image(ei, 2)
    assert binned.shape == (227, 227) and binned.sum() == 1.0


def test_subset_validation(geometry):
    assert geometry.subset([9, 10, 11]).view_numbers == (9, 10, 11)
    with pytest.raises(CalibrationError, match="not used"):
        geometry.subset([10, 21])
    with pytest.raises(CalibrationError, match="empty"):
        geometry.subset([])
    with pytest.raises(CalibrationError, match=r"names view\(s\) \[9\] more than once"):
        geometry.subset([9, 9, 10])
    with pytest.raises(CalibrationError, match=r"view list '9,9,10' names view\(s\) \[9\] more than once"):
        parse_views("9,9,10")
    with pytest.raises(CalibrationError, match="more than once"):
        parse_views("8-10,10")


def test_csv_round_trip_is_exact(geometry, tmp_path):
    path = tmp_path / "calibration.csv"
    geometry.to_csv(path)
    assert FIMicGeometry.from_csv(path) == geometry


def _write_bad(tmp_path, geometry, mutate):
    path = tmp_path / "calibration.csv"
    geometry.to_csv(path)
    df = pd.read_csv(path)
    df = mutate(df)
    df.to_csv(path, index=False)
    return path


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda df: df.drop(columns=["a_y"]), "lacks column"),
        (lambda df: df.assign(b_x=df.b_x.where(df.view != 3, np.nan)), "NaN"),
        (lambda df: df.assign(view=df.view.where(df.view != 2, 1)), "duplicate"),
        (lambda df: df.assign(used=False), "no view is marked used"),
        (lambda df: df.assign(px_per_um=df.px_per_um.where(df.view != 5, 0.3)), "px_per_um differs"),
        (lambda df: df.assign(b_x=df.b_x.where(df.view != 4, 9000.0)),
         r"view 4: lens centre \(b_x, b_y\) = \(9000.0, 629.9\) px lies outside the 2400 × 2048 px sensor"),
        (lambda df: df.assign(b_y=df.b_y.where(df.view != 19, -40.0)), "view 19: lens centre"),
    ],
)
def test_malformed_csv_gives_clear_error(geometry, tmp_path, mutate, message, capsys):
    path = _write_bad(tmp_path, geometry, mutate)
    with pytest.raises(CalibrationError, match=message):
        FIMicGeometry.from_csv(path)
    assert main(["geometry", "--calibration", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:")


def test_a_crop_past_the_sensor_edge_is_refused(geometry):
    near_edge = replace(geometry.view(19), b_y=2000.0)  # the centre is on the sensor, its EI is not
    moved = replace(geometry, views=tuple(near_edge if v.number == 19 else v for v in geometry.views))
    with pytest.raises(CalibrationError, match="view 19: its 454-px elemental image at column .* extends past"):
        moved.crop(np.zeros(geometry.sensor_shape, np.float32), near_edge)


def test_an_unused_lens_may_lie_off_the_sensor(geometry, tmp_path):
    path = _write_bad(tmp_path, geometry, lambda df: df.assign(b_x=df.b_x.where(df.view != 20, -5000.0)))
    assert FIMicGeometry.from_csv(path).view(20).b_x == -5000.0


def test_cli_write_to_an_unwritable_path_is_one_line(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert main(["geometry", "--write", str(blocker / "calibration.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "a file is in the way; choose another path with --write FILE" in err
    assert main(["geometry", "--write", str(tmp_path)]) == 2
    assert f"calibration file {tmp_path} is a folder" in capsys.readouterr().err


def test_cli_prints_view_table(capsys):
    assert main(["geometry"]) == 0
    out = capsys.readouterr().out
    assert "a_x" in out and "b_y" in out and len(out.strip().splitlines()) == 2 + 23
