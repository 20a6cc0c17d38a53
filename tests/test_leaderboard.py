"""The leaderboard: worst instant per job, best real method, the baselines' floor, declared columns only."""

from __future__ import annotations

import json
import math
import re
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench.core.columns import Column
from bench.report.leaderboard import build, leaderboard_text
from test_runner import command_line, plugins  # noqa: F401  (fixtures: the run command with test plug-ins)

COLUMNS = (
    Column("mask_nrmse", "NRMSE in beamlets", "", "lower", headline=True),
    Column("velocity_rms_pct", "velocity error", "% u_max", "lower", "pair", headline=True, nan_ok=True),
    Column("ssim", "SSIM", "", "higher"),  # not a headline column: stays out
)


def _rows(method: str, nrmse: tuple[float, float], velocity: float, baseline: bool = False) -> list[dict]:
    return [{"dataset": "d", "method": method, "job_key": method, "instant": i, "status": "ok", "error": "",
             "baseline": baseline, "mask_nrmse": nrmse[i], "velocity_rms_pct": velocity, "ssim": 0.9,
             "metric_warnings": ""} for i in (0, 1)]


TABLE = pd.DataFrame(_rows("rld", (0.04, 0.05), 1.6) + _rows("sart", (0.05, 0.09), 40.0)
                     + _rows("zsmear", (0.01, 0.08), 30.0, baseline=True))


def test_per_instant_columns_are_taken_at_the_worst_instant():
    board = build(TABLE, COLUMNS)
    assert [c.name for c in board.columns] == ["mask_nrmse", "velocity_rms_pct"]
    frame = board.frame.set_index("method")
    assert frame.loc["zsmear", "mask_nrmse"] == 0.08  # exact at t0, wrong at t1: its worst instant counts
    assert list(board.frame["method"]) == ["rld", "sart", "zsmear"]  # baselines last


def test_best_is_a_real_method_and_the_floor_flags_worse_ones():
    board = build(TABLE, COLUMNS)
    assert board.best("d", COLUMNS[0]) == "rld" and board.best("d", COLUMNS[1]) == "rld"
    assert [c.name for c in board.below_floor("d", "sart")] == ["mask_nrmse", "velocity_rms_pct"]
    assert board.below_floor("d", "rld") == [] and board.below_floor("d", "zsmear") == []


def test_text_marks_best_floor_and_failures():
    failed = pd.DataFrame([{"dataset": "d", "method": "broken", "job_key": "b", "instant": 0, "status": "failed",
                            "error": "RuntimeError: diverged", "baseline": False, "mask_nrmse": math.nan,
                            "velocity_rms_pct": math.nan, "ssim": math.nan, "metric_warnings": ""}])
    text = leaderboard_text(pd.concat([TABLE, failed], ignore_index=True), COLUMNS)
    lines = text.splitlines()
    assert "NRMSE in beamlets" in lines[0] and "velocity error" in lines[0] and "SSIM" not in lines[0]
    assert "[% u_max]" in lines[1] and lines[2] == "d"  # units in a second header row; one block per dataset
    assert "0.05*" in next(line for line in lines if line.startswith("  rld"))
    assert "0.09!" in next(line for line in lines if "sart" in line)
    assert "  zsmear°" in text and "failed: broken on d: RuntimeError: diverged" in text
    wide = leaderboard_text(TABLE, COLUMNS, wide=True).splitlines()
    assert "velocity error [% u_max]" in wide[0] and "SSIM" in wide[0]  # every column, full headings


# ------------------------------------------------------------------ a terminal that reads at 100 columns
def test_columns_without_a_value_are_dropped_and_infinite_times_are_not_best():
    time_to = Column("time_to_x_wall", "wall time to x", "s", "lower", "job", headline=True, nan_ok=True,
                     short="to x")
    empty = Column("axial_length_error_um", "axial length error", "µm", "lower", headline=True, nan_ok=True)
    table = TABLE.assign(time_to_x_wall=math.inf, axial_length_error_um=math.nan)
    text = leaderboard_text(table, (*COLUMNS, time_to, empty))
    assert "axial" not in text  # empty for every job: left out
    assert "inf" in text and "inf*" not in text  # no method reached the target: none is best
    assert build(table, (*COLUMNS, time_to)).best("d", time_to) is None


def test_the_leaderboard_of_a_quick_run_fits_in_100_columns(command_line, capsys):
    """The repository's metrics and the engine's columns, as a run prints them (``make demo``'s layout)."""
    assert command_line("--methods", "exact,noisy,broken", "--datasets", "tiny_a,tiny_b") == 1
    out = capsys.readouterr().out
    board = out[out.index("  method"):out.index("results:")]
    assert "mask SSIM" in board and "wall" in board and "exact" in board and "failed: broken" in board
    longest = max(len(line) for line in board.splitlines())
    print(board)
    assert longest <= 100, f"longest leaderboard line {longest} characters:\n{board}"


def _demo_columns() -> tuple[Column, ...]:
    """Every column a ``make demo`` job declares: the repository's metrics (default parameters), the engine's
    own and the times to quality."""
    from bench.core.columns import ENGINE_COLUMNS
    from bench.core.registry import default_registry
    from bench.scoring.time_to_quality import COLUMNS as TIME_TO_QUALITY

    registry = default_registry()
    metrics = [c for name in registry.names("metrics") for c in registry.get("metrics", name)().columns()]
    return (*metrics, *ENGINE_COLUMNS, *TIME_TO_QUALITY)


def _typical(column: Column, rng) -> float:
    """A value of the size ``column`` takes in a quick run."""
    if column.name.startswith("time_to_"):
        return rng.choice([math.inf, 3.0 + 200 * rng.random()])
    scale = {"MB": 2000.0, "s": 300.0, "µm": 400.0, "dB": 40.0}.get(column.unit, 1.0)
    scale = 100.0 if "%" in column.unit or column.name == "iterations" else scale
    return scale * rng.random()


def _widest(column: Column, rng) -> float:
    """A value that prints as wide as ``column``'s format allows for a sensible magnitude (negative, exponent)."""
    if column.name.startswith("time_to_"):
        return -1.23456e-5
    return -123456.789 if "f" in column.digits else -1.23456e-5


def _demo_table(value) -> pd.DataFrame:
    """The rows of ``make demo`` (every method of methods/ on poiseuille and turbulent, lab imaging, two
    instants), each declared column filled by ``value(column, rng)``, one failed job and a metric warning."""
    from bench.core.registry import default_registry

    registry, rng, declared = default_registry(), np.random.default_rng(0), _demo_columns()
    rows = []
    for dataset in ("poiseuille", "turbulent"):
        for method in registry.names("methods"):
            baseline = bool(getattr(registry.get("methods", method), "baseline", False))
            failed = (method, dataset) == ("hash", "turbulent")
            for instant in (0, 1):
                rows.append({
                    "dataset": dataset, "method": method, "job_key": f"{method}-{dataset}", "instant": instant,
                    "status": "failed" if failed else "ok", "baseline": baseline,
                    "error": "RuntimeError: CUDA out of memory while allocating the hash table of level 11 "
                             "(tried to allocate 2.00 GiB)" if failed else "",
                    "metric_warnings": "velocity: 40 % of the slices rejected (no correlation peak above the "
                                       "noise)" if method == "zsmear" else "",
                    "dataset_params": json.dumps({"preset": "lab", "grid": 64}),
                    **{c.name: math.nan if failed else value(c, rng) for c in declared},
                })
    return pd.DataFrame(rows)


@pytest.mark.parametrize("value", [_typical, _widest])
def test_the_leaderboard_of_make_demo_fits_in_100_columns(value):
    """A realistic table: every headline column the real metrics, the engine and the times to quality
    declare, the method names of methods/; the longest line is measured."""
    from bench.core.registry import default_registry

    declared, table = _demo_columns(), _demo_table(value)
    text = leaderboard_text(table, declared)
    longest = max(text.splitlines(), key=len)
    assert len(longest) <= 100, f"longest leaderboard line, {len(longest)} characters: {longest!r}\n{text}"
    headline = [c for c in declared if c.headline]
    assert {"mask_ssim", "mask_nrmse", "velocity_rms_pct", "wall_s", "time_to_velocity_5pct_wall"} <= \
        {c.name for c in headline}
    labels = [label for line in text.splitlines() if line.startswith("  method")
              for label in re.split(r"\s{2,}", line.strip())[1:]]
    assert labels == [c.short_label for c in headline if c.scope != "job"] + \
        [c.short_label for c in headline if c.scope == "job"]  # the headline columns, short labels, times last
    assert "wall" in labels and "[s]" in text and "[MB]" in text  # wall time; units in a header row
    for method in default_registry().names("methods"):
        assert f"  {method}" in text
    assert "poiseuille (lab imaging)" in text and "failed: hash on turbulent: RuntimeError" in text
    assert "warning: zsmear on poiseuille: velocity" in text
    wide = leaderboard_text(table, declared, wide=True)
    assert all(c.heading in wide for c in declared if c.name in table and table[c.name].notna().any())


def test_wide_columns_fold_into_blocks_that_fit():
    many = tuple(Column(f"c{i}", f"column {i}", "µm", "lower", headline=True, short=f"col {i}") for i in range(12))
    table = pd.DataFrame([{"dataset": "d", "method": m, "job_key": m, "instant": 0, "status": "ok", "error": "",
                           "baseline": False, "metric_warnings": "", **{c.name: 1234.5678 for c in many}}
                          for m in ("backprojection", "rld")])
    lines = leaderboard_text(table, many).splitlines()
    assert max(map(len, lines)) <= 100 and sum(line.startswith("  method") for line in lines) == 2
    assert all(f"col {i}" in "\n".join(lines) for i in range(12))


def test_progress_goes_to_lines_without_escapes_when_stderr_is_not_a_terminal(command_line, capfd, tmp_path):
    from bench import cli

    assert cli.main(["run", "--out", str(tmp_path / "results"), "--data", str(tmp_path / "data"),
                     "--datasets", "tiny_a,tiny_b", "--methods", "exact"]) == 0  # not --quiet
    err = capfd.readouterr().err
    assert "\r" not in err and "\x1b[" not in err
    assert err.splitlines() == ["jobs: 1/2 job", "jobs: 2/2 job"]  # one line per job


def test_a_run_and_its_report_write_no_redraws_to_a_log(command_line, capfd, tmp_path, monkeypatch):
    """``run --report`` with progress on (no --quiet), stderr a file: no carriage return, no escape code."""
    from bench import cli

    monkeypatch.setattr("bench.report.page.REPORTS_ROOT", None)
    monkeypatch.setattr("bench.report.figures.png", lambda fig: b"PNG")  # the figures are built, not encoded
    assert cli.main(["run", "--out", str(tmp_path / "results"), "--data", str(tmp_path / "data"),
                     "--datasets", "tiny_a", "--methods", "exact,noisy", "--report"]) == 0
    err = capfd.readouterr().err
    assert "\r" not in err and "\x1b" not in err and err.splitlines() == ["jobs: 1/2 job", "jobs: 2/2 job"]


def test_every_progress_display_goes_through_the_one_policy():
    """No module but bench/core/progress.py draws tqdm bars itself (they would redraw in a log)."""
    root = Path(__file__).resolve().parent.parent
    users = [path.relative_to(root).as_posix() for folder in ("bench", "methods", "datasets", "metrics")
             for path in sorted((root / folder).rglob("*.py")) if "tqdm" in path.read_text(encoding="utf-8")]
    assert users == ["bench/core/progress.py"]


def test_progress_bars_redraw_only_on_a_terminal(monkeypatch):
    from bench.core import progress

    monkeypatch.setattr(progress, "on_terminal", lambda: False)
    assert progress.progress_bar(total=3).disable and progress.progress_bar(total=3, enabled=False).disable
    assert isinstance(progress.progress_bar(total=3, per_line=True), progress.LineProgress)
    monkeypatch.setattr(progress, "on_terminal", lambda: True)
    bar = progress.progress_bar(total=3, per_line=True, file=open(os.devnull, "w"))
    assert not bar.disable
    bar.close()
