"""The run loop: every (method, dataset) job → metrics per instant → the results store.

``python -m bench run`` resolves a :class:`bench.run.plan.Plan`, names the
run after a hash of its inputs and runs each job not yet stored: repeating a command computes nothing, a job
any earlier run under the same results folder computed is reused (the job
cache, :mod:`bench.store.results`), an interrupted run resumes with the first
unfinished job, and a job stored as failed is tried again. ``--repeat N`` runs
every job N times with redrawn seeds (:mod:`bench.run.repetition`); the run
folder's ``summary.csv`` holds the medians and intervals (:mod:`bench.report.summary`).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import pandas as pd

from bench.core import registry as plugin_registry
from bench.core.progress import progress_bar
from bench.scoring.agreement import AGREEMENT_COLUMNS, AGREEMENT_FILE, TRUTH, agreement_text, write_agreement
from bench.core.columns import Column
from bench.core.errors import BenchError
from bench.core.files import writable_dir
from bench.core.geometry import parse_views
from bench.run.jobs import Pending, check_workers, execute_jobs, repetition_columns
from bench.run.plan import Plan, make_plan
from bench.report.leaderboard import build, leaderboard_text
from bench.report.summary import SUMMARY_FILE
from bench.store.reader import StoredRun
from bench.store.results import ResultStore, job_cache

# --------------------------------------------------------------------- a run
def write_summary(store: ResultStore, table: pd.DataFrame) -> Path | None:
    """Write the summary of the headline columns of ``table`` over its repetitions (:mod:`bench.report.summary`)
    into the run folder of ``store`` as :data:`bench.report.summary.SUMMARY_FILE`; its path (None, and no
    file, without repetitions: the leaderboard holds every value)."""
    summary = build(table, store.read_columns()).summary
    return store.write_run_table(SUMMARY_FILE, summary) if summary is not None else None


@dataclass
class RunOutcome:
    """What :func:`run` did: the run folder, the job keys computed here, reused from the job cache (computed
    by another run) and skipped (already in the run folder), the plan's rows and columns."""

    run_dir: Path
    results_path: Path
    computed: list[str]
    skipped: list[str]
    table: pd.DataFrame
    columns: tuple[Column, ...] = ()
    reused: list[str] = field(default_factory=list)

    @property
    def failed(self) -> bool:
        return bool(len(self.table)) and bool((self.table["status"] != "ok").any())


def run(
    plan: Plan,
    *,
    out: Path,
    data_root: Path,
    progress: bool = True,
    workers: int = 1,
    ensure_dataset: Callable[..., Path] | None = None,
    load_case: Callable[..., Any] | None = None,
) -> RunOutcome:
    """Run every job of ``plan`` not yet stored under ``out/<run-id>/`` (:func:`bench.run.jobs.execute_jobs`).

    Jobs in the job cache ``out/jobs/`` are linked, not computed; the run
    folder appears with its first finished job. ``ensure_dataset(name, *,
    root, overrides, profile, progress[, calibration]) -> Path`` and
    ``load_case(path, *, views, binning) -> (Problem, Truth)`` default to
    :mod:`bench.store.datasets`.
    """
    out = writable_dir(Path(out), "results folder", "choose another with --out DIR")
    store = ResultStore.open(out / plan.run_id, inputs=plan.inputs(), view_numbers=plan.view_numbers)
    all_jobs = plan.jobs()
    skipped = [job.key for job in all_jobs if store.job_status(job.key) == "ok"]
    pending = [Pending(plan, job, repetition_columns(job)) for job in all_jobs if job.key not in skipped]
    computed: list[str] = []
    reused: list[str] = []
    with progress_bar(total=len(all_jobs), initial=len(skipped), desc="jobs", unit="job", enabled=progress,
                      per_line=True, dynamic_ncols=True) as bar:
        def done(key: str, here: bool) -> None:
            (computed if here else reused).append(key)
            bar.update()

        execute_jobs(store, pending, cache=job_cache(out), data_root=Path(data_root), workers=workers,
                     progress=progress, ensure_dataset=ensure_dataset, load_case=load_case, on_done=done)
    results_path = store.rebuild()
    table = store.read()
    keys = [job.key for job in all_jobs]
    table = table[table["job_key"].isin(keys)].reset_index(drop=True) if len(table) else table
    if len(table):
        first = table["repeat"] == 0 if "repeat" in table else slice(None)
        write_agreement(store.run_dir, table[first])  # the methods compared on one realisation of the noise
        write_summary(store, table)
    return RunOutcome(store.run_dir, results_path, computed, skipped, table, store.read_columns(), reused)


def cli_run(args: argparse.Namespace) -> tuple[int, Path]:
    """``python -m bench run``: (0 when every job succeeded, 1 when any failed; the run folder)."""
    workers = check_workers(args.workers)
    if args.views is not None and not args.views.strip(", "):
        raise BenchError("--views is empty: give views such as '9,10,11' or '1-6,9', or leave it out for all")
    registry = plugin_registry.default_registry()
    plan = make_plan(
        registry,
        methods=args.methods,
        datasets=args.datasets,
        profile=args.profile,
        assignments=args.set,
        views=parse_views(args.views),
        device=args.device,
        calibration=args.calibration,
        data_root=args.data,
        imaging=args.imaging,
        repeat=args.repeat,
    )
    outcome = run(plan, out=args.out, data_root=args.data, progress=not args.quiet,
                  workers=workers)
    print(f"run {plan.run_id}: {len(outcome.computed)} job(s) computed, {len(outcome.reused)} reused from "
          f"earlier runs, {len(outcome.skipped)} already stored")
    print(leaderboard_text(outcome.table, outcome.columns, wide=args.wide))
    agreement, _ = StoredRun(outcome.run_dir).run_table(AGREEMENT_FILE, AGREEMENT_COLUMNS)
    if agreement is not None and len(agreement):
        with_truth = set(agreement.loc[agreement["reference"] == TRUTH, "dataset"])
        text = agreement_text(agreement[~agreement["dataset"].isin(with_truth)])
        if text:
            print(text)
    print(f"results: {outcome.results_path}")
    return (1 if outcome.failed else 0), outcome.run_dir
