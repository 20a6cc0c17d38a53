"""Training of a FluidNeRF field on the elemental images of a problem (thesis §3.1.5).

Each iteration draws ``rays`` random (instant, pixel) pairs over all views
and instants, renders them with ``samples`` jittered samples per ray and
takes an Adam step on the mean squared error against the measured pixels
(Eq. 3.3 up to the constant factor 1/R, to which Adam is insensitive); the
learning rate decays exponentially by the factor ``lr_decay`` over
``iterations``. One network represents every instant (time concatenated to
the encoded position).

Images are divided by their maximum over all instants and views (one scale),
so the targets lie in [0, 1]; the returned volumes are multiplied back and
are in image intensity per µm of depth (a ray's Σ E·Δz reproduces its pixel).
Before the first step the field's output bias is set so that it renders the
mean training pixel (:meth:`NeuralField.set_output_level`).

A regular lattice of pixels (every ``stride``-th pixel along both axes of
every EI, at most 32 × 32 per EI) is held out of training; its rendered
sub-images give the projection SSIM and NRMSE of the history every
``eval_every`` iterations; at the same cadence the field evaluated on the
whole eval grid goes to the engine's monitor, which scores it (the method
never sees the truth). The held-out NRMSE (mean over instants) also
chooses when to stop: after ``holdout_patience`` evaluations without a
lower one training ends, and the field of the lowest is returned
(``info["best_iteration"]``; the rule of :mod:`bench.recon.holdout`, on the
held-out lattice). ``wall_s`` counts training time only (evaluation
excluded; its total is ``info["eval_s"]``).

With a checkpoint folder the state (:class:`bench.neural.checkpoint.TrainingState`)
is saved atomically at every evaluation and when training stops, in a file
named after a fingerprint of the parameters and the problem; a later run with
the same inputs resumes from it and continues the same loss curve. A non-finite loss (or parameters)
stops training without overwriting the last good checkpoint and raises
:class:`TrainingDiverged`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd
import torch
from skimage.metrics import structural_similarity
from torch import nn

from bench.core.errors import BenchError, DatasetError, ParameterError
from bench.core.progress import progress_bar
from bench.neural.field import NeuralField
from bench.neural.rays import RayTable
from bench.neural.render import render
from bench.neural.sampling import DepthProposal, PixelProposal, RaySampler, occupancy_from_images
from bench.neural.regularisation import TotalVariation
from bench.core.problem import EvalGrid, Problem, Reconstruction
from bench.neural.checkpoint import Checkpoint, TrainingState

HOLDOUT_MAX_SIDE = 32  # held-out sub-image side per EI, px
RENDER_CHUNK_RAYS = 4096
GRID_CHUNK_POINTS = 1 << 18
# Adam as in instant-NGP (Müller et al. 2022): β₂ = 0.99, ε = 1e-15; the same for every encoding.
ADAM_BETAS = (0.9, 0.99)
ADAM_EPS = 1e-15


class TrainingDiverged(BenchError):
    """The training loss (or a parameter) became NaN or infinite.

    ``reconstruction`` holds the history up to the failure and
    ``info["failed"] = True`` with the ``reason``; its volumes are NaN. The
    last good checkpoint (``checkpoint``) is kept.
    """

    def __init__(self, reason: str, reconstruction: Reconstruction, checkpoint: Path | None) -> None:
        where = f"; the last good checkpoint is {checkpoint}" if checkpoint else ""
        super().__init__(f"{reason}{where}: lower learning_rate or check the images for NaN/inf")
        self.reason = reason
        self.reconstruction = reconstruction
        self.checkpoint = checkpoint


@dataclass(frozen=True)
class TrainingParams:
    """Training settings shared by the neural methods (thesis Tables 3.1, 4.1)."""

    rays: int = 2048  # rays per iteration, Table 3.1
    samples: int = 64  # samples per ray, Table 3.1
    learning_rate: float = 1e-4  # Table 3.1
    lr_decay: float = 0.1  # learning rate after `iterations`, relative to the start (exponential decay)
    iterations: int = 4000  # §3.1.5
    time_budget_s: float | None = None  # stop (and checkpoint) once training took this long
    eval_every: int = 100  # iterations between held-out / volume metrics and checkpoints
    seed: int = 0
    device: str = "cpu"  # "cpu" or "cuda"
    checkpoint_dir: str | None = None  # folder for resumable checkpoints (None: none written)
    ray_sampling: str = "uniform"  # "uniform", or "intensity": rays drawn by pixel intensity (bench.neural.sampling)
    uniform_fraction: float = 0.25  # share of the ray draws spread uniformly over the pixels (intensity sampling)
    depth_sampling: str = "uniform"  # "uniform" strata, or "occupancy": depths where a back-projection sees light
    holdout_patience: int = 3  # evaluations without a lower held-out NRMSE before training stops (0: never)
    tv_weight: float = 0.0  # weight of the total variation on random cubes in the loss (bench.neural.regularisation)

    def __post_init__(self) -> None:
        positive = {"rays": self.rays, "samples": self.samples, "iterations": self.iterations,
                    "eval_every": self.eval_every}
        for name, value in positive.items():
            if value < 1:
                raise ParameterError(f"{name} must be ≥ 1, not {value}")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ParameterError(f"learning_rate must be a positive number, not {self.learning_rate}")
        if not 0 < self.lr_decay <= 1:
            raise ParameterError(f"lr_decay is the final/initial learning-rate ratio, in (0, 1]; not {self.lr_decay}")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise ParameterError(f"time_budget_s must be > 0 s (or none), not {self.time_budget_s}")
        if self.ray_sampling not in ("uniform", "intensity"):
            raise ParameterError(f"ray_sampling must be 'uniform' or 'intensity', not {self.ray_sampling!r}")
        if self.depth_sampling not in ("uniform", "occupancy"):
            raise ParameterError(f"depth_sampling must be 'uniform' or 'occupancy', not {self.depth_sampling!r}")
        if not 0 < self.uniform_fraction <= 1:
            raise ParameterError(f"uniform_fraction must lie in (0, 1] (a floor keeps the loss unbiased), "
                                 f"not {self.uniform_fraction}")
        if not (math.isfinite(self.tv_weight) and self.tv_weight >= 0):
            raise ParameterError(f"tv_weight must be a number ≥ 0 (0: no total variation term), not {self.tv_weight}")
        if self.holdout_patience < 0:
            raise ParameterError(f"holdout_patience must be ≥ 0 evaluations (0: train every iteration), "
                                 f"not {self.holdout_patience}")
        check_device(self.device)


def check_device(device: str) -> None:
    """Raise :class:`ParameterError` unless ``device`` is ``cpu`` or an available ``cuda``."""
    if device == "cpu":
        return
    if device == "cuda" or device.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise ParameterError("device=cuda requested but this torch has no usable CUDA device; use device=cpu")
        return
    raise ParameterError(f"device must be 'cpu' or 'cuda', not {device!r}")


# --------------------------------------------------------------------- data
@dataclass
class TrainingData:
    """Targets and rays of a problem, on the training device.

    ``targets`` (n_instants, n_views·h·w) are the images over ``image_scale``;
    ``train_pixels`` the pixel indices (into the flattened (view, v, u) order)
    whose rays cross the box and are not held out; ``holdout_pixels`` the
    lattice of held-out pixels, forming sub-images of ``holdout_shape``
    (n_views, hh, ww).
    """

    rays: RayTable
    targets: torch.Tensor
    times: torch.Tensor
    image_scale: float
    train_pixels: torch.Tensor
    holdout_pixels: torch.Tensor
    holdout_shape: tuple[int, int, int]
    holdout_stride: int
    rays_outside_box: int

    @classmethod
    def from_problem(cls, problem: Problem, device: torch.device) -> "TrainingData":
        images = np.asarray(problem.images, dtype=np.float32)
        if images.shape[1] == 0:
            raise DatasetError("the problem has no views: choose a non-empty view subset")
        if not np.isfinite(images).all():
            raise DatasetError("the images hold NaN or infinite values: rebuild or clean the dataset")
        scale = float(images.max())
        if not scale > 0:
            raise DatasetError("the images are all zero (or negative): nothing to reconstruct")
        n_instants, n_views, h, w = images.shape
        rays = RayTable.from_geometry(problem.geometry, (h, w), problem.eval_grid.bounds_um)
        stride = max(4, math.ceil(max(h, w) / HOLDOUT_MAX_SIDE))
        lattice = np.zeros((h, w), dtype=bool)
        lattice[stride // 2 :: stride, stride // 2 :: stride] = True
        holdout = torch.from_numpy(np.broadcast_to(lattice, (n_views, h, w)).ravel().copy())
        train = rays.hit & ~holdout
        if not bool(train.any()):
            raise DatasetError(
                "no pixel ray crosses the measurement box: check the calibration, the view subset and "
                "the eval grid bounds"
            )
        t_norm = normalised_times(problem.times_s)
        hh, ww = lattice[stride // 2 :: stride].shape[0], lattice[0, stride // 2 :: stride].shape[0]
        return cls(
            rays=_to_device(rays, device),
            targets=torch.from_numpy(images.reshape(n_instants, -1) / scale).to(device),
            times=torch.tensor(t_norm, dtype=torch.float32, device=device),
            image_scale=scale,
            train_pixels=torch.nonzero(train).ravel().to(device),
            holdout_pixels=torch.nonzero(holdout).ravel().to(device),
            holdout_shape=(n_views, hh, ww),
            holdout_stride=stride,
            rays_outside_box=int((~rays.hit).sum()),
        )

    @property
    def n_instants(self) -> int:
        return int(self.targets.shape[0])

    def view_of(self, pixels: torch.Tensor) -> torch.Tensor:
        _, h, w = self.rays.shape
        return torch.div(pixels, h * w, rounding_mode="floor")


def normalised_times(times_s: np.ndarray) -> np.ndarray:
    """The instants' times mapped to [0, 1] (first 0, last 1; all 0 for one instant): the field's time input."""
    times = np.asarray(times_s, dtype=np.float64)
    span = times.max() - times.min()
    return (times - times.min()) / span if span > 0 else np.zeros_like(times)


def _to_device(rays: RayTable, device: torch.device) -> RayTable:
    return dataclasses.replace(
        rays, **{f.name: getattr(rays, f.name).to(device) for f in dataclasses.fields(rays) if f.name != "shape"}
    )


def render_pixels(
    field: nn.Module, data: TrainingData, pixels: torch.Tensor, instants: torch.Tensor, samples: int,
    generator: torch.Generator | None = None, proposal: PixelProposal | None = None,
) -> torch.Tensor:
    """Rendered normalised intensities of ``pixels`` at ``instants`` (both (R,) on the device); depths drawn from
    ``proposal`` when training (a ``generator``)."""
    r = data.rays
    views = data.view_of(pixels)
    z_near, z_far = r.z_near_um[pixels], r.z_far_um[pixels]
    depths = (proposal.sample(pixels, z_near, z_far, samples, generator)
              if proposal is not None and generator is not None else None)
    return render(field, r.x0_um[pixels], r.y0_um[pixels], r.a_x[views], r.a_y[views], z_near, z_far,
                  data.times[instants], samples, generator, depths)


# ------------------------------------------------------------------ metrics
@torch.no_grad()
def holdout_metrics(field: nn.Module, data: TrainingData, samples: int) -> list[dict[str, float]]:
    """Projection SSIM (mean over views) and NRMSE on the held-out sub-images, one dict per instant."""
    out = []
    for instant in range(data.n_instants):
        pixels = data.holdout_pixels
        predicted = torch.cat([
            render_pixels(field, data, chunk, torch.full_like(chunk, instant), samples)
            for chunk in pixels.split(RENDER_CHUNK_RAYS)
        ]).cpu().numpy().reshape(data.holdout_shape)
        target = data.targets[instant, pixels].cpu().numpy().reshape(data.holdout_shape)
        span = float(target.max() - target.min()) or 1.0
        if min(data.holdout_shape[1:]) >= 7:
            ssim = float(np.mean([
                structural_similarity(t, p, data_range=span, win_size=7) for t, p in zip(target, predicted)
            ]))
        else:
            ssim = float("nan")
        nrmse = float(np.sqrt(np.mean((predicted - target) ** 2)) / span)
        out.append({"proj_ssim": ssim, "proj_nrmse": nrmse})
    return out


@torch.no_grad()
def evaluate_grid(
    field: nn.Module, eval_grid: EvalGrid, t: float, device: torch.device, stride: tuple[int, int, int] = (1, 1, 1)
) -> np.ndarray:
    """E (nz', ny', nx') on the voxel centres ``[::sz, ::sy, ::sx]`` of ``eval_grid``, in chunks of z-slabs."""
    zs, ys, xs = (torch.tensor(eval_grid.axis_um(a)[::s], dtype=torch.float32, device=device)
                  for a, s in zip("zyx", stride))
    slab = max(1, GRID_CHUNK_POINTS // (len(ys) * len(xs)))
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    out = []
    for z_chunk in zs.split(slab):
        zz = z_chunk[:, None, None].expand(-1, *yy.shape)
        points = torch.stack([xx.expand_as(zz), yy.expand_as(zz), zz], dim=-1).reshape(-1, 3)
        values = field(points, torch.full((points.shape[0],), t, device=device))
        out.append(values.reshape(zz.shape).cpu())
    return torch.cat(out).numpy()


# ----------------------------------------------------------------- one step
def make_optimizer(field: nn.Module, learning_rate: float) -> torch.optim.Adam:
    """Adam over every parameter of the field (β = (0.9, 0.99), ε = 1e-15 as in instant-NGP).

    The fused kernel (same update, one pass over the 12 M table entries:
    10 ms instead of 50 ms on this 2-core CPU) where this torch has it.
    """
    try:
        return torch.optim.Adam(field.parameters(), lr=learning_rate, betas=ADAM_BETAS, eps=ADAM_EPS, fused=True)
    except (RuntimeError, ValueError):
        return torch.optim.Adam(field.parameters(), lr=learning_rate, betas=ADAM_BETAS, eps=ADAM_EPS)


def training_step(
    field: nn.Module, optimizer: torch.optim.Optimizer, data: TrainingData, rays: int, samples: int,
    generator: torch.Generator, sampler: RaySampler | None = None, proposal: PixelProposal | None = None,
    regulariser: TotalVariation | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Draw ``rays`` (instant, pixel) pairs (uniformly, or from ``sampler``), render them and take one step.

    Returns the loss (mean squared error, importance-weighted with a sampler;
    detached; the ``regulariser``'s term is added to what is minimised, not
    to this), the squared errors (R,) and the instants (R,). The step is
    skipped when the loss is not finite.
    """
    device = data.targets.device
    if sampler is None:
        instants = torch.randint(data.n_instants, (rays,), generator=generator).to(device)
        pick = torch.randint(len(data.train_pixels), (rays,), generator=generator).to(device)
        pixels, weights = data.train_pixels[pick], None
    else:
        instants, pixels, weights = sampler.draw(data.train_pixels, rays, generator)
    predicted = render_pixels(field, data, pixels, instants, samples, generator, proposal)
    squared = (predicted - data.targets[instants, pixels]) ** 2
    loss = squared.mean() if weights is None else (weights * squared).mean()
    total = loss if regulariser is None else loss + regulariser(field, generator)
    if bool(torch.isfinite(total)):
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
    return loss.detach(), squared.detach(), instants


def _finite(model: nn.Module) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in model.parameters())


def _proposal(problem: Problem, data: TrainingData, params: TrainingParams, device: torch.device
              ) -> PixelProposal | None:
    """The depth proposal of ``depth_sampling = "occupancy"`` (the images' back-projected occupancy) along every
    pixel's ray, else None."""
    if params.depth_sampling != "occupancy":
        return None
    occupancy = occupancy_from_images(problem.geometry, problem.images, problem.eval_grid.bounds_um)
    grid = DepthProposal(torch.from_numpy(occupancy.astype(np.float32)).to(device), problem.eval_grid.bounds_um)
    r = data.rays
    views = data.view_of(torch.arange(len(r.x0_um), device=device))
    return PixelProposal.of_rays(grid, r.x0_um, r.y0_um, r.a_x[views], r.a_y[views], r.z_near_um, r.z_far_um)


def _per_instant_loss(squared: torch.Tensor, instants: torch.Tensor, n_instants: int) -> np.ndarray:
    """Mean squared error of the step's rays per instant (0 for an instant the step drew no ray of)."""
    total = torch.zeros(n_instants, device=squared.device).index_add_(0, instants, squared)
    counts = torch.bincount(instants, minlength=n_instants).clamp(min=1)
    return (total / counts).cpu().numpy()


# ----------------------------------------------------------------- training
def train_field(
    problem: Problem,
    field: NeuralField,
    params: TrainingParams,
    *,
    method: str,
    implementation: str,
    stop_after: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    monitor: Callable[[int, Any], None] | None = None,
    show_progress: bool = True,
) -> Reconstruction:
    """Train ``field`` on ``problem`` and return its volumes on the eval grid.

    ``stop_after`` ends this call after that many iterations (with a
    checkpoint), as an interrupted job would; ``progress(iteration, total)``
    is called after every iteration and ``monitor(iteration, volumes)`` at
    every evaluation. Raises :class:`TrainingDiverged` on a
    non-finite loss and :class:`ParameterError` when ``time_budget_s`` is too
    short for a single iteration.
    """
    device = torch.device(params.device)
    data = TrainingData.from_problem(problem, device)
    field.set_output_level(float(data.targets[:, data.train_pixels].mean()))
    field = field.to(device)
    optimizer = make_optimizer(field, params.learning_rate)
    state = TrainingState(
        model=field, optimizer=optimizer,
        scheduler=torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=params.lr_decay ** (1.0 / params.iterations)),
        generator=torch.Generator().manual_seed(params.seed + 1),
    )
    sampler = (RaySampler.by_intensity(data.targets, data.train_pixels, params.uniform_fraction)
               if params.ray_sampling == "intensity" else None)
    proposal = _proposal(problem, data, params, device)
    regulariser = (TotalVariation(params.tv_weight, problem.eval_grid.bounds_um, problem.eval_grid.spacing_um,
                                  data.times) if params.tv_weight > 0 else None)
    checkpoint = Checkpoint.of(params.checkpoint_dir, method, params, problem, implementation)
    resumed_from = checkpoint.restore(state, device)
    eval_s = 0.0

    def volumes_now(grid: EvalGrid | None = None) -> np.ndarray:
        """The field on ``grid`` (default the eval grid; the engine may ask for its coarser iterate grid)."""
        return np.stack([
            evaluate_grid(field, grid or problem.eval_grid, float(t), device) for t in data.times.tolist()
        ]).astype(np.float32) * np.float32(data.image_scale)

    best = _BestField()

    def evaluate() -> None:
        nonlocal eval_s
        start = time.perf_counter()
        field.eval()
        metrics = holdout_metrics(field, data, params.samples)
        for instant, values in enumerate(metrics):
            state.rows[-data.n_instants + instant].update(values)
        best.update(state.iteration, float(np.mean([m["proj_nrmse"] for m in metrics])), field)
        if monitor is not None:
            monitor(state.iteration, volumes_now)
        field.train()
        eval_s += time.perf_counter() - start

    def diverged(reason: str) -> TrainingDiverged:
        return _diverged(reason, problem, state.rows, state.iteration, params, checkpoint.kept)

    calls = 0
    stopped = "completed"
    bar = progress_bar(total=params.iterations, initial=state.iteration, desc=method, enabled=show_progress, leave=False)
    try:
        while state.iteration < params.iterations:
            if stop_after is not None and calls >= stop_after:
                stopped = "stop_after"
                break
            if params.time_budget_s is not None and state.train_s >= params.time_budget_s:
                stopped = "time_budget"
                break
            start = time.perf_counter()
            lr = optimizer.param_groups[0]["lr"]
            loss, squared, instants = training_step(field, optimizer, data, params.rays, params.samples,
                                                    state.generator, sampler, proposal, regulariser)
            if not bool(torch.isfinite(loss)):
                raise diverged(f"training loss became {loss.item()} at iteration {state.iteration + 1}")
            state.scheduler.step()
            per_instant = _per_instant_loss(squared, instants, data.n_instants)
            state.iteration += 1
            calls += 1
            state.train_s += time.perf_counter() - start
            state.rows.extend({"instant": instant, "iteration": state.iteration, "wall_s": state.train_s,
                               "loss": float(per_instant[instant]), "lr": lr} for instant in range(data.n_instants))
            if state.iteration % params.eval_every == 0 or state.iteration == params.iterations:
                if not _finite(field):
                    raise diverged(f"a network parameter became NaN or infinite at iteration {state.iteration}")
                evaluate()
                checkpoint.save(state)
                if params.holdout_patience and best.evaluations_since >= params.holdout_patience:
                    stopped = "holdout"
            if (params.time_budget_s is not None and calls == 1 and resumed_from is None
                    and state.train_s > params.time_budget_s and state.iteration < params.iterations):
                raise ParameterError(
                    f"time_budget_s={params.time_budget_s:g} s is too small: one training iteration took "
                    f"{state.train_s:.2f} s; allow at least {10 * state.train_s:.0f} s or lower rays/samples"
                )
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.3e}")
            if progress is not None:
                progress(state.iteration, params.iterations)
            if stopped == "holdout":
                break
    finally:
        bar.close()
    if stopped not in ("completed", "holdout") and _finite(field):
        if state.rows and "proj_ssim" not in state.rows[-1]:
            evaluate()
        checkpoint.save(state)
    if params.holdout_patience:
        best.restore(field)  # the evaluated field with the lowest held-out NRMSE

    start = time.perf_counter()
    volumes = volumes_now()
    eval_s += time.perf_counter() - start
    info = _info(data, params, implementation, checkpoint.path, resumed_from, field)
    info.update({"stopped": stopped, "train_s": state.train_s, "eval_s": eval_s, "best_iteration": best.iteration,
                 "seconds_per_iteration": state.train_s / state.iteration if state.iteration else float("nan")})
    return Reconstruction(volumes=volumes, history=_history(state.rows), iterations=state.iteration,
                          device=str(device), info=info)


class _BestField:
    """The evaluated field with the lowest mean held-out NRMSE over the instants: its iteration and weights."""

    def __init__(self) -> None:
        self.iteration: int | None = None
        self.nrmse = math.inf
        self.evaluations_since = 0
        self._weights: dict[str, torch.Tensor] | None = None

    def update(self, iteration: int, nrmse: float, field: nn.Module) -> None:
        if nrmse < self.nrmse:
            self.iteration, self.nrmse, self.evaluations_since = iteration, nrmse, 0
            self._weights = {k: v.detach().clone() for k, v in field.state_dict().items()}
        else:
            self.evaluations_since += 1

    def restore(self, field: nn.Module) -> None:
        """Load the best weights into ``field`` (nothing before the first evaluation)."""
        if self._weights is not None:
            field.load_state_dict(self._weights)


def _history(rows: list[dict[str, float]]) -> pd.DataFrame:
    columns = ["instant", "iteration", "wall_s", "loss", "lr", "proj_ssim", "proj_nrmse"]
    frame = pd.DataFrame(rows, columns=columns)
    return frame.astype({"instant": "int64", "iteration": "int64"})


def _info(data: TrainingData, params: TrainingParams, implementation: str, checkpoint: Path | None,
          resumed_from: int | None, field: nn.Module) -> dict[str, Any]:
    return {
        "failed": False,
        "implementation": implementation,
        "n_parameters": int(sum(p.numel() for p in field.parameters())),
        "image_scale": data.image_scale,
        "volume_units": "image intensity per µm of depth",
        "rays_outside_box": data.rays_outside_box,
        "holdout_stride_px": data.holdout_stride,
        "threads": torch.get_num_threads(),
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "resumed_from": resumed_from,
    }


def _diverged(reason: str, problem: Problem, rows: list[dict[str, float]], iteration: int,
              params: TrainingParams, kept: Path | None) -> TrainingDiverged:
    volumes = np.full((problem.n_instants, *problem.eval_grid.shape), np.nan, dtype=np.float32)
    info = {"failed": True, "reason": reason, "checkpoint": None if kept is None else str(kept)}
    reconstruction = Reconstruction(volumes=volumes, history=_history(rows), iterations=iteration,
                                    device=params.device, info=info)
    return TrainingDiverged(reason, reconstruction, kept)
