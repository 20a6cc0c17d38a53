"""A training run's checkpoint: the state that continues a run, saved atomically and named by a fingerprint.

The state is the model, the optimiser, the learning-rate scheduler, the
sampling RNG, the iteration, the training time (s) and the history rows.
The file ``<folder>/<method>-<fingerprint>.pt`` is named after a hash of
everything that decides the training trajectory (:func:`fingerprint`), so a
later run with the same inputs resumes from it and continues the same loss
curve, and a run with other inputs never does.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from bench.core.files import atomic_write
from bench.core.problem import Problem

# Parameters that do not change the training trajectory, left out of the checkpoint fingerprint.
NOT_FINGERPRINTED = ("time_budget_s", "checkpoint_dir", "eval_every")


def fingerprint(method: str, params: Any, problem: Problem, implementation: str) -> str:
    """Hash (16 hex digits) of everything that determines the training trajectory."""
    settings = {k: v for k, v in dataclasses.asdict(params).items() if k not in NOT_FINGERPRINTED}
    h = hashlib.sha256(json.dumps({"method": method, "params": settings, "implementation": implementation},
                                  sort_keys=True, default=str).encode())
    h.update(np.ascontiguousarray(problem.images, dtype=np.float32).tobytes())
    h.update(np.asarray(problem.times_s, dtype=np.float64).tobytes())
    geometry = problem.geometry
    h.update(json.dumps([geometry.view_numbers, geometry.px_per_um, geometry.binning,
                         [dataclasses.astuple(v) for v in geometry.used_views],
                         problem.eval_grid.bounds_um, problem.eval_grid.shape]).encode())
    return h.hexdigest()[:16]


@dataclass
class TrainingState:
    """What a training loop carries from one iteration to the next."""

    model: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    generator: torch.Generator
    iteration: int = 0
    train_s: float = 0.0
    rows: list[dict[str, float]] = field(default_factory=list)


@dataclass(frozen=True)
class Checkpoint:
    """The checkpoint file of one training run (``path`` None: no checkpointing)."""

    path: Path | None

    @classmethod
    def of(cls, folder: str | Path | None, method: str, params: Any, problem: Problem,
           implementation: str) -> "Checkpoint":
        if folder is None:
            return cls(None)
        return cls(Path(folder) / f"{method}-{fingerprint(method, params, problem, implementation)}.pt")

    def restore(self, state: TrainingState, device: torch.device) -> int | None:
        """Load the saved state into ``state``; the iteration it resumes from, None without a saved file."""
        if self.path is None or not self.path.exists():
            return None
        saved = torch.load(self.path, map_location=device, weights_only=True)
        state.model.load_state_dict(saved["model"])
        state.optimizer.load_state_dict(saved["optimizer"])
        state.scheduler.load_state_dict(saved["scheduler"])
        state.generator.set_state(saved["generator"])
        state.iteration, state.train_s, state.rows = saved["iteration"], saved["train_s"], list(saved["history"])
        return state.iteration

    def save(self, state: TrainingState) -> None:
        """Write ``state`` atomically (a kill mid-write leaves the previous file)."""
        if self.path is None:
            return
        saved = {"model": state.model.state_dict(), "optimizer": state.optimizer.state_dict(),
                 "scheduler": state.scheduler.state_dict(), "generator": state.generator.get_state(),
                 "iteration": state.iteration, "train_s": state.train_s, "history": state.rows}
        atomic_write(self.path, lambda path: torch.save(saved, path))

    @property
    def kept(self) -> Path | None:
        """The file, where one was saved."""
        return self.path if self.path is not None and self.path.exists() else None
