"""``python -m bench reproduce``: bad input, the plan of the thesis cases, the side-by-side table."""

from __future__ import annotations

import json
import math

import pandas as pd
import pytest

from bench import cli
from bench.run import reproduce
from bench.core.errors import BenchError


@pytest.mark.parametrize("argv, message", [
    (["reproduce", "nonsense"], "unknown reproduce target 'nonsense'; available: thesis"),
    (["reproduce", "thesis", "--profile", "fast"], "reproduce has no profile 'fast'; available: medium, paper"),
    (["reproduce", "thesis", "--device", "tpu"], "device must be 'cpu' or 'cuda'"),
])
def test_bad_requests_exit_2_with_one_line(argv, message, capsys, tmp_path):
    assert cli.main([*argv, "--out", str(tmp_path / "r"), "--data", str(tmp_path / "d"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
    assert not (tmp_path / "r").exists()


def test_cuda_without_cuda_is_refused(monkeypatch):
    monkeypatch.setattr("torch.cuda.is_available", lambda: False)
    with pytest.raises(BenchError, match="no usable CUDA device"):
        reproduce.check_request("thesis", "medium", "cuda")


def test_the_plan_holds_the_three_thesis_cases_at_the_medium_size():
    plan = reproduce.thesis_plan("medium")
    pairs = sorted((job.method.name, job.dataset.name) for job in plan.jobs())
    assert pairs == sorted(reproduce.THESIS_CASES)
    assert plan.binning == 2
    assert {d.name: d.params.grid for d in plan.datasets} == {"poiseuille": 128, "turbulent": 128}
    assert plan.run_id.startswith("medium-")
    paper = reproduce.thesis_plan("paper")
    assert paper.binning == 1 and {d.params.grid for d in paper.datasets} == {256}
    assert {m.name: m.params.iterations for m in paper.methods} == {"hash": 4000, "fourier": 4000}
    assert paper.run_id != plan.run_id


def test_a_set_line_reaches_the_plan():
    plan = reproduce.thesis_plan("medium", assignments=["poiseuille.preset=thesis"])
    assert {d.name: d.params.preset for d in plan.datasets}["poiseuille"] == "thesis"


def _fake_table() -> pd.DataFrame:
    """Result rows of the three thesis jobs, two instants each, with round numbers."""
    rows = []
    for method, dataset, wall in (("hash", "poiseuille", 300.0), ("hash", "turbulent", 320.0),
                                  ("fourier", "poiseuille", 900.0)):
        for instant in (0, 1):
            rows.append({"method": method, "dataset": dataset, "instant": instant, "status": "ok",
                         "ssim": 0.95 - 0.01 * instant, "psnr_db": 30.0, "mse": 0.001,
                         "fwhm_um_z-700": 88.0, "fwhm_truth_um_z-700": 90.5, "fwhm_um_z0": 92.0,
                         "fwhm_truth_um_z0": 91.0, "fwhm_um_z700": 89.0, "fwhm_truth_um_z700": 90.0,
                         "wall_s": wall, "device": "cpu", "threads": 2,
                         "dataset_params": json.dumps({"preset": "ideal", "renderer": "exact"})})
    return pd.DataFrame(rows)


def test_the_comparison_sets_ours_beside_the_thesis_with_the_difference():
    frame = reproduce.comparison(_fake_table())
    assert len(frame) == len(reproduce.THESIS_FIGURES)

    def row(method, dataset, instant, quantity):
        hit = frame[(frame.method == method) & (frame.dataset == dataset) & (frame.quantity == quantity)
                    & ((frame.instant == instant) if instant is not None else frame.instant.isna())]
        assert len(hit) == 1
        return hit.iloc[0]

    ssim = row("hash", "poiseuille", 1, "ssim")
    assert (ssim.thesis, ssim.ours) == (0.9672, 0.94) and ssim.source == "Table 4.4"
    assert ssim.difference == pytest.approx(0.94 - 0.9672)
    assert row("fourier", "poiseuille", 0, "psnr_db").difference == pytest.approx(30.0 - 25.05)
    assert row("hash", "turbulent", 0, "mse").thesis == 0.003074
    fwhm = row("hash", "poiseuille", 1, "fwhm_um_z0")
    assert (fwhm.thesis, fwhm.thesis_truth, fwhm.ours, fwhm.our_truth) == (103, 95, 92.0, 91.0)
    time = row("fourier", "poiseuille", None, "wall_s")
    assert (time.thesis, time.ours) == (13481.0, 900.0)
    assert time.ratio == pytest.approx(900 / 13481)


def test_missing_jobs_leave_nan_and_failed_jobs_do_not_count():
    table = _fake_table()
    table.loc[table.method == "fourier", "status"] = "failed"
    frame = reproduce.comparison(table[table.dataset != "turbulent"])
    assert frame[frame.dataset == "turbulent"].ours.isna().all()
    assert frame[frame.method == "fourier"].ours.isna().all()
    assert frame[(frame.method == "hash") & (frame.dataset == "poiseuille")].ours.notna().all()


def test_the_section_html_escapes_and_names_the_differing_conditions():
    table = _fake_table()
    frame = reproduce.comparison(table)
    notes = reproduce.conditions(table, "medium")
    body = reproduce.comparison_html(frame, notes)
    assert body.count("<tr>") == len(frame) + 1
    assert "RTX 5040" in body and "cpu (2 threads)" in body
    assert "binned 2 × 2" in body and "JHTDB" in body and "preset ideal (exact renderer)" in body
    assert "−0.0272" in body or "-0.0272" in body  # t1 SSIM 0.94 against 0.9672
    assert "<script" not in body
    thesis_images = table.assign(dataset_params=json.dumps({"preset": "thesis", "renderer": "montecarlo",
                                                            "blur_sigma_px": 1.0}))
    thesis_notes = reproduce.conditions(thesis_images, "paper")
    assert not any("Monte Carlo splatting" in n for n in thesis_notes)
    assert any("σ = 1 px" in n and "gives no σ" in n for n in thesis_notes)
    assert not any("binned" in n for n in reproduce.conditions(thesis_images, "paper"))


def test_the_text_table_lists_every_figure():
    text = reproduce.comparison_text(reproduce.comparison(_fake_table()))
    assert len(text.splitlines()) == len(reproduce.THESIS_FIGURES) + 1
    assert not math.isnan(reproduce.comparison(_fake_table()).ours.iloc[0])


def test_the_command_runs_the_plan_and_hands_the_section_to_the_report(monkeypatch, tmp_path, capsys):
    """The command's wiring, with the run and the report replaced (no training here)."""
    from types import SimpleNamespace

    ran, written = [], []

    def fake_run(plan, *, out, data_root, progress):
        ran.append(plan)
        return SimpleNamespace(table=_fake_table(), run_dir=tmp_path / plan.run_id, computed=["a"], reused=[],
                               skipped=[], failed=False)

    def fake_report(run_dir, out=None, *, progress=False, extra_sections=()):
        written.append((run_dir, list(extra_sections)))
        return tmp_path / "index.html"

    monkeypatch.setattr(reproduce, "run", fake_run)
    monkeypatch.setattr("bench.report.page.write_report", fake_report)
    assert cli.main(["reproduce", "thesis", "--out", str(tmp_path), "--data", str(tmp_path), "--quiet"]) == 0
    assert [sorted((j.method.name, j.dataset.name) for j in p.jobs()) for p in ran] == [sorted(reproduce.THESIS_CASES)]
    (run_dir, sections), = written
    assert run_dir == tmp_path / ran[0].run_id
    assert [title for title, _ in sections] == [reproduce.SECTION_TITLE]
    assert "Table 4.5" in sections[0][1]
    assert "Table 4.6" in capsys.readouterr().out
