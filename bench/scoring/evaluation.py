"""The engine's scoring: every metric on every iterate a method reports and on its final volumes.

The pattern is benchopt's Objective: a method never sees how it is scored.
It hands its current volumes to a :class:`Monitor` (the ``monitor`` argument
of ``reconstruct``) at its own evaluation cadence; the :class:`Evaluator`,
which alone holds the :class:`bench.core.truth.Truth`, scores them with the same
metric plug-ins that score the final result, so a convergence history and its
result row come from one code path.

Each metric declares its columns (:mod:`bench.core.columns`). A metric whose
declaration is malformed, that returns an undeclared column, a non-number or
a NaN where it declared a number, or that raises, is reported with its file
and skipped for the rest of the job; the other metrics still run.
"""

from __future__ import annotations

import hashlib
import inspect
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from bench.core.columns import ENGINE_COLUMNS, Column, as_columns
from bench.core.errors import ParameterError
from bench.core.plugins import Volumes
from bench.core.problem import Problem
from bench.core.truth import Truth
from bench.scoring.iterate_grid import MAX_ITERATE_SIDE, block_mean, coarse_problem_truth, iterate_blocks
from bench.scoring.normalise import normalise_pair
from bench.scoring.oracle import TARGETS
from bench.scoring.quality import SSIM_SIGMA, background, ssim_map


class IterateError(ValueError):
    """An iterate handed to the monitor is not a volume stack on the eval grid."""


def check_volumes(volumes: Any, problem: Problem, what: str = "volumes") -> np.ndarray:
    """``volumes`` as an array (instants, nz, ny, nx) of finite values; IterateError otherwise."""
    expected = (problem.n_instants, *problem.eval_grid.shape)
    if not isinstance(volumes, np.ndarray) or volumes.shape != expected:
        shape = getattr(volumes, "shape", type(volumes).__name__)
        raise IterateError(f"{what} have shape {shape}; expected {expected} (instants, nz, ny, nx) as a numpy array")
    bad = int(np.count_nonzero(~np.isfinite(volumes)))
    if bad:
        raise IterateError(f"{what} hold {bad} NaN or infinite voxels of {volumes.size}")
    return volumes


def plugin_file(obj: Any) -> str:
    """The source file of a plug-in instance or class (``?`` when unknown)."""
    try:
        return inspect.getsourcefile(obj if inspect.isclass(obj) else type(obj)) or "?"
    except TypeError:
        return "?"


@dataclass
class Scoring:
    """What a metric sees while scoring one stack of volumes: the problem, the truth, shared steps
    (the :class:`bench.core.plugins.Scoring` protocol)."""

    problem: Problem
    truth: Truth
    volumes: np.ndarray
    displacement_um: np.ndarray | None = None
    """The method's own displacement field of the stack (``Reconstruction.displacement_um``), None without one."""
    _pairs: dict[tuple[int, str], tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, repr=False)
    _maps: dict[tuple[int, str, float], np.ndarray | None] = field(default_factory=dict, repr=False)
    _backgrounds: dict[int, tuple[float, float]] = field(default_factory=dict, repr=False)
    floors: dict[Any, tuple[dict[str, float], pd.DataFrame]] = field(default_factory=dict, repr=False)
    """The truth's own scores of the pair metrics (the estimator's floor), by metric: they depend on the truth
    alone, so an :class:`Evaluator` shares this dict between the stacks it scores."""

    @property
    def grid(self):
        return self.problem.eval_grid

    def normalised(self, instant: int, method: str) -> tuple[np.ndarray, np.ndarray]:
        """``normalise_pair(volume, truth, method)`` of one instant, computed once per scoring."""
        key = (instant, method)
        if key not in self._pairs:
            truth = self.truth.volumes[instant] if self.truth.volumes is not None else self.volumes[instant]
            self._pairs[key] = normalise_pair(self.volumes[instant], truth, method)
        return self._pairs[key]

    def ssim_map(self, instant: int, method: str, sigma: float = SSIM_SIGMA) -> np.ndarray | None:
        """:func:`bench.scoring.quality.ssim_map` of the normalised pair, computed once per scoring."""
        key = (instant, method, sigma)
        if key not in self._maps:
            self._maps[key] = ssim_map(*self.normalised(instant, method), sigma=sigma)
        return self._maps[key]

    def mask(self, instant: int) -> np.ndarray:
        """The truth's beamlet mask of ``instant`` (:meth:`Truth.beamlet_mask`)."""
        return self.truth.beamlet_mask(instant, self.grid)

    def background(self, instant: int) -> tuple[float, float]:
        """:func:`bench.scoring.quality.background` of the raw volume outside the mask, computed once per scoring."""
        if instant not in self._backgrounds:
            self._backgrounds[instant] = background(self.volumes[instant], self.mask(instant))
        return self._backgrounds[instant]


def over_pairs_with_floor(volumes: np.ndarray, scoring: Scoring,
                          pair_table: Callable[[np.ndarray, int], pd.DataFrame],
                          errors: Callable[[pd.DataFrame], Mapping[str, float]]) -> tuple[dict[str, float], pd.DataFrame]:
    """A pair metric's values on the reconstruction and, prefixed ``truth_``, on the truth itself (the floor of
    the estimator): ``pair_table(stack, i)`` measures instant i → i + 1 of a stack, ``errors`` scores the
    concatenated table of every consecutive pair. The returned table has ``pair`` and ``source`` columns."""
    def measured(stack: np.ndarray, source: str, prefix: str) -> tuple[dict[str, float], pd.DataFrame]:
        table = pd.concat([pair_table(stack, i).assign(pair=i) for i in range(scoring.problem.n_instants - 1)],
                          ignore_index=True)
        return {prefix + k: v for k, v in errors(table).items()}, table.assign(source=source)

    values, table = measured(volumes, "recon", "")
    tables = [table]
    if scoring.truth.volumes is not None:
        # One floor per metric (its errors and its pair table's code): the truth does not change between stacks.
        key = (errors.__module__, errors.__qualname__, getattr(pair_table, "__code__", pair_table))
        if key not in scoring.floors:
            scoring.floors[key] = measured(scoring.truth.volumes, "truth", "truth_")
        floor_values, floor_table = scoring.floors[key]
        values.update(floor_values)
        tables.append(floor_table)
    return values, pd.concat(tables, ignore_index=True)


@dataclass
class Scores:
    """Values of one scored stack: per instant (instant and pair columns) and the metrics' tables."""

    per_instant: list[dict[str, float]]
    tables: dict[str, pd.DataFrame]


class Evaluator:
    """Holds the truth and the metrics of a job; scores volume stacks.

    ``warnings`` collects one line per skipped metric (name, file, reason).
    """

    def __init__(self, metrics: Sequence[Any], problem: Problem, truth: Truth) -> None:
        self.problem, self.truth = problem, truth
        self._floors: dict[Any, tuple[dict[str, float], pd.DataFrame]] = {}
        self.warnings: list[str] = []
        self.declared: dict[str, tuple[Column, ...]] = {}
        self.metrics: list[Any] = []
        taken = {c.name for c in ENGINE_COLUMNS}
        for metric in metrics:
            if metric.needs_ground_truth and truth.volumes is None:
                continue
            try:
                columns = as_columns(metric.columns())
                wrong = [c.name for c in columns if c.scope != metric.scope]
                if wrong:
                    raise ParameterError(f"columns {', '.join(wrong)} do not have the metric's scope {metric.scope!r}")
                clash = sorted(taken & {c.name for c in columns})
                if clash:
                    raise ParameterError(f"columns {', '.join(clash)} are already declared by another metric")
            except Exception as exc:
                self._skip(metric, f"malformed column declaration: {exc}")
                continue
            taken |= {c.name for c in columns}
            self.declared[metric.name] = columns
            self.metrics.append(metric)

    @property
    def columns(self) -> tuple[Column, ...]:
        """Every column this job can write: the engine's, then each metric's."""
        return ENGINE_COLUMNS + tuple(c for m in self.metrics for c in self.declared[m.name])

    def _skip(self, metric: Any, reason: str) -> None:
        self.warnings.append(f"metric {metric.name} ({plugin_file(metric)}): {reason}; skipped")
        if metric in self.metrics:
            self.metrics.remove(metric)

    def _checked(self, metric: Any, values: Any) -> dict[str, float]:
        """``values`` checked against the metric's declaration (ParameterError when they do not fit)."""
        if not isinstance(values, Mapping):
            raise ParameterError(f"returned {type(values).__name__}, not a mapping of column → value")
        declared = {c.name: c for c in self.declared[metric.name]}
        undeclared = sorted(set(values) - set(declared))
        if undeclared:
            raise ParameterError(f"returned undeclared column(s) {', '.join(map(str, undeclared))}")
        out = {}
        for name, value in values.items():
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ParameterError(f"column {name} is {type(value).__name__}, not a number")
            value = float(value)
            if math.isnan(value) and not declared[name].nan_ok:
                raise ParameterError(f"column {name} is NaN but was declared a number (set nan_ok=True if undefined values are expected)")
            out[name] = value
        return out

    def _run(self, metric: Any, compute: Callable[[], Any]) -> Any:
        try:
            return compute()
        except Exception as exc:
            self._skip(metric, f"{type(exc).__name__}: {exc}")
            return None

    def score(self, volumes: np.ndarray, displacement_um: np.ndarray | None = None) -> Scores:
        """Every metric's values on ``volumes`` (instants, nz, ny, nx) and, where the method reports one, its
        displacement field (``Reconstruction.displacement_um``, already checked)."""
        scoring = Scoring(self.problem, self.truth, volumes, displacement_um, floors=self._floors)
        per_instant: list[dict[str, float]] = [{} for _ in range(self.problem.n_instants)]
        tables: dict[str, pd.DataFrame] = {}
        for metric in list(self.metrics):
            if metric.scope == "instant":
                found = []
                for i in range(self.problem.n_instants):
                    found.append(self._run(metric, lambda i=i: self._checked(metric, metric.compute(volumes[i],
                                                                                                      scoring, i))))
                    if metric not in self.metrics:  # skipped: no partial rows, one warning
                        break
                else:
                    for values, row in zip(found, per_instant):
                        row.update(values)
            else:
                result = self._run(metric, lambda: metric.compute_pair(volumes, scoring))
                if result is None:
                    continue
                values, table = result
                values = self._run(metric, lambda: self._checked(metric, values))
                if values is None:
                    continue
                for row in per_instant:
                    row.update(values)
                if table is not None and len(table):
                    tables[metric.name] = table
        return Scores(per_instant, tables)


FINGERPRINT_BLOCKS = (4, 4, 4)  # a coarse iterate's fingerprint: block means of 4³ coarse voxels (32³ at 256³)
FINGERPRINT_TOLERANCE = 0.02  # relative RMS difference within which the returned volumes are that iterate


def _takes_grid(volumes: Callable[..., np.ndarray]) -> bool:
    """Whether an iterate function takes a ``grid`` keyword (:data:`bench.core.plugins.Volumes`)."""
    try:
        return "grid" in inspect.signature(volumes).parameters
    except (TypeError, ValueError):
        return False


def _digest(volumes: np.ndarray) -> str:
    return hashlib.blake2b(np.ascontiguousarray(volumes).view(np.uint8), digest_size=16).hexdigest()


class Monitor:
    """The callback a method reports its iterates to: ``monitor(iteration, volumes)``.

    ``volumes`` is an array (instants, nz, ny, nx) on the eval grid, or a
    function returning one (so the time to produce it for scoring is not
    charged to the method). The time spent here is subtracted from the
    method's wall and CPU time; each iterate becomes one history row per
    instant with ``wall_s`` and ``cpu_s`` of the method so far.
    """

    def __init__(self, evaluator: Evaluator, coarse: Evaluator | None = None,
                 blocks: tuple[int, int, int] = (1, 1, 1)) -> None:
        self.evaluator = evaluator
        self.coarse = coarse
        """Scores the iterates on block means of ``blocks`` voxels (:mod:`bench.scoring.iterate_grid`); None: on
        the eval grid, like the result."""
        self.blocks = blocks
        self.rows: list[dict[str, float]] = []
        self.scoring_wall_s = 0.0
        self.scoring_cpu_s = 0.0
        self._start = (time.perf_counter(), time.process_time())
        self._scored: dict[str, tuple[int, Scores]] = {}  # digest of every scored stack: its iteration, scores
        self.returned_iteration: int | None = None
        # With coarse scoring: per oracle target column, (worst-instant value, iteration, full-grid stack) of the best
        # iterate so far, and the full-grid rows of the returned volumes and those iterates (oracle_rows()).
        self._best: dict[str, tuple[float, int, np.ndarray]] = {}
        self._full_rows: list[dict[str, float]] = []
        # Iterates a method evaluated on the coarse grid itself (a field's ``volumes(grid=...)``): a small block
        # mean of each, to find which of them the returned volumes are (final()).
        self._fingerprints: dict[int, np.ndarray] = {}

    @classmethod
    def for_job(cls, metrics: Sequence[Any], problem: Problem, truth: Truth,
                max_side: int = MAX_ITERATE_SIDE) -> "Monitor":
        """The monitor of a job: iterates on the coarse grid where an axis of the eval grid is longer than
        ``max_side`` voxels (:func:`bench.scoring.iterate_grid.iterate_blocks`), the result on the eval grid."""
        evaluator = Evaluator(metrics, problem, truth)
        blocks = iterate_blocks(problem.eval_grid.shape, max_side)
        if blocks == (1, 1, 1):
            return cls(evaluator)
        coarse = Evaluator(evaluator.metrics, *coarse_problem_truth(problem, truth, blocks))
        coarse.warnings = evaluator.warnings  # one list of skipped metrics for the job
        return cls(evaluator, coarse, blocks)

    def elapsed(self) -> tuple[float, float]:
        """Wall and CPU seconds of the method since the start, scoring excluded."""
        wall, cpu = self._start
        return (time.perf_counter() - wall - self.scoring_wall_s, time.process_time() - cpu - self.scoring_cpu_s)

    def __call__(self, iteration: int, volumes: Volumes) -> None:
        wall_s, cpu_s = self.elapsed()
        tic = (time.perf_counter(), time.process_time())
        what = f"the iterate of iteration {iteration}"
        try:
            if self.coarse is not None and callable(volumes) and _takes_grid(volumes):
                grid = self.coarse.problem.eval_grid
                stack = check_volumes(volumes(grid=grid), self.coarse.problem, what=f"{what} on the {grid.shape} grid")
                self._record_coarse(int(iteration), wall_s, cpu_s, stack)
                return
            stack = volumes() if callable(volumes) else volumes
            stack = check_volumes(stack, self.evaluator.problem, what=what)
            self._record(int(iteration), wall_s, cpu_s, stack)
        finally:
            self.scoring_wall_s += time.perf_counter() - tic[0]
            self.scoring_cpu_s += time.process_time() - tic[1]

    def _record(self, iteration: int, wall_s: float, cpu_s: float, stack: np.ndarray) -> Scores:
        if self.coarse is None:
            scores = self.evaluator.score(stack)
        else:
            scores = self.coarse.score(block_mean(stack, self.blocks))
            self._keep_best(iteration, stack, scores)
        self._append(iteration, wall_s, cpu_s, scores)
        self._scored[_digest(stack)] = (iteration, scores)
        return scores

    def _append(self, iteration: int, wall_s: float, cpu_s: float, scores: Scores) -> None:
        for instant, values in enumerate(scores.per_instant):
            self.rows.append({"iteration": iteration, "instant": instant, "wall_s": wall_s, "cpu_s": cpu_s,
                              **values})

    def _record_coarse(self, iteration: int, wall_s: float, cpu_s: float, stack: np.ndarray) -> None:
        """An iterate the method evaluated on the coarse grid: scored there; only its fingerprint is kept."""
        self._append(iteration, wall_s, cpu_s, self.coarse.score(stack))
        self._fingerprints[iteration] = block_mean(stack, FINGERPRINT_BLOCKS)

    def _returned_coarse_iterate(self, volumes: np.ndarray) -> int | None:
        """The coarse-evaluated iterate whose fingerprint is nearest the returned volumes', within
        :data:`FINGERPRINT_TOLERANCE` relative RMS difference (None: none is)."""
        mine = block_mean(block_mean(volumes, self.blocks), FINGERPRINT_BLOCKS)
        scale = float(np.sqrt(np.mean(mine.astype(np.float64) ** 2))) or 1.0
        distances = {i: float(np.sqrt(np.mean((f.astype(np.float64) - mine) ** 2))) / scale
                     for i, f in self._fingerprints.items() if f.shape == mine.shape}
        if not distances:
            return None
        nearest = min(distances, key=distances.get)
        return nearest if distances[nearest] <= FINGERPRINT_TOLERANCE else None

    def _keep_best(self, iteration: int, stack: np.ndarray, scores: Scores) -> None:
        """Keep the full-grid stack of the best coarse-scored iterate of every oracle target column."""
        for column, *_ in TARGETS:
            values = [row.get(column, math.nan) for row in scores.per_instant]
            if not values or any(math.isnan(v) for v in values):
                continue
            worst = max(values)
            if column not in self._best or worst < self._best[column][0]:
                shared = next((s for _, i, s in self._best.values() if i == iteration), None)
                self._best[column] = (worst, iteration, shared if shared is not None else stack.copy())

    def final(self, iteration: int, volumes: np.ndarray, displacement_um: np.ndarray | None = None) -> Scores:
        """Scores of the returned volumes: those of a scored iterate when it is the same stack (a method that
        returns its best iterate), else new ones (then also appended to the history at ``iteration``).
        :attr:`returned_iteration` says which iterate of the history was returned. With the method's
        displacement field the returned stack is scored again with it; the history keeps the volumes' own
        scores (iterates carry no field), so the oracle columns compare like with like. With coarse iterate
        scoring the returned volumes and the oracle's iterates are scored again on the eval grid; returned
        volumes that a field evaluated on the coarse grid before are found by their fingerprint."""
        found = self._scored.get(_digest(volumes))
        coarse_iterate = self._returned_coarse_iterate(volumes) if found is None and self._fingerprints else None
        if found is not None:
            self.returned_iteration, scores = found
        elif coarse_iterate is not None:  # scored on the eval grid below
            self.returned_iteration = coarse_iterate
        else:
            wall_s, cpu_s = self.elapsed()
            self.returned_iteration = int(iteration)
            scores = self._record(int(iteration), wall_s, cpu_s, volumes)
        if self.coarse is not None:
            scores = self.evaluator.score(volumes)
            self._full_rows = self._rows_of(self.returned_iteration, scores)
            done = {self.returned_iteration}
            for _, best_iteration, stack in self._best.values():
                if best_iteration not in done:
                    done.add(best_iteration)
                    self._full_rows += self._rows_of(best_iteration, self.evaluator.score(stack))
            self._best.clear()
        return scores if displacement_um is None else self.evaluator.score(volumes, displacement_um)

    @staticmethod
    def _rows_of(iteration: int, scores: Scores) -> list[dict[str, float]]:
        return [{"iteration": iteration, "instant": i, **values} for i, values in enumerate(scores.per_instant)]

    def oracle_rows(self, history: pd.DataFrame) -> pd.DataFrame:
        """The scored iterates the oracle chooses among: the whole ``history`` when iterates are scored on the
        eval grid or were evaluated on the coarse grid by the method (a field: then the oracle and the returned
        iterate are both coarse figures), else the full-grid scores of the returned volumes and of each target's
        best coarse iterate."""
        return history if self.coarse is None or self._fingerprints else pd.DataFrame(self._full_rows)

    def history(self, diagnostics: pd.DataFrame | None) -> pd.DataFrame:
        """The scored iterates joined with the method's own diagnostics (loss, residual) by iteration and instant."""
        scored = pd.DataFrame(self.rows)
        if diagnostics is None or not len(diagnostics):
            return scored
        diagnostics = diagnostics.rename(columns={"wall_s": "method_wall_s"})
        if not len(scored):
            return diagnostics.rename(columns={"method_wall_s": "wall_s"})
        keys = ["iteration", "instant"]
        diagnostics = diagnostics.drop(columns=[c for c in scored if c in diagnostics and c not in keys])
        merged = scored.merge(diagnostics, on=keys, how="outer").sort_values(keys, kind="stable")
        merged["wall_s"] = merged["wall_s"].fillna(merged.pop("method_wall_s")) if "method_wall_s" in merged else merged["wall_s"]
        return merged.reset_index(drop=True)
