"""Neural sampling where the signal is: unbiased ray and depth importance sampling, occupancy from images."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from bench.neural.sampling import DepthProposal, PixelProposal, RaySampler, occupancy_from_images

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_training import tiny_case  # noqa: E402  (the tiny ray-integrated beamlet problem)


def test_intensity_sampling_is_unbiased_and_prefers_bright_pixels():
    rng = np.random.default_rng(0)
    targets = torch.from_numpy(rng.exponential(size=(2, 500)).astype(np.float32) ** 4)
    train = torch.arange(0, 500, 2)
    sampler = RaySampler.by_intensity(targets, train, uniform_fraction=0.25)
    generator = torch.Generator().manual_seed(1)
    instants, pixels, weights = sampler.draw(train, 200_000, generator)
    values = targets[instants, pixels].double()
    exact = float(targets[:, train].double().mean())
    estimate = float((weights.double() * values).mean())
    assert abs(estimate - exact) < 0.02 * exact  # importance weights keep the mean
    bright = targets[:, train].reshape(-1).argmax()
    assert sampler.probability[bright] > 5 / sampler.probability.numel()
    assert set(torch.unique(pixels).tolist()) <= set(train.tolist())


def test_depth_proposal_estimates_the_line_integral_without_bias_and_with_less_variance():
    bounds = ((-768.0, 768.0), (-768.0, 768.0), (-900.0, 900.0))
    occupancy = torch.zeros((16, 16, 16))
    occupancy[6:8] = 1.0  # a slab around z = −112 µm … 0
    proposal = DepthProposal(occupancy, bounds)
    n = 4000
    zero = torch.zeros(n)
    near, far = torch.full((n,), -900.0), torch.full((n,), 900.0)
    generator = torch.Generator().manual_seed(0)
    z, weights = proposal.sample(zero, zero, zero, zero, near, far, 8, generator)

    def field(depth):
        return torch.exp(-((depth + 56.0) ** 2) / (2 * 30.0**2))

    exact = 30.0 * np.sqrt(2 * np.pi)
    estimates = (field(z) * weights).sum(dim=1)
    assert abs(float(estimates.mean()) - exact) < 0.03 * exact
    uniform = (field(near[:, None] + (torch.arange(8) + torch.rand((n, 8), generator=generator)) * 225.0)
               * 225.0).sum(dim=1)
    assert float(estimates.std()) < 0.5 * float(uniform.std())


def test_occupancy_from_the_images_holds_the_beamlets_and_little_else():
    problem, truth = tiny_case()
    occupancy = occupancy_from_images(problem.geometry, problem.images, problem.eval_grid.bounds_um, side=32)
    bright = truth.max(axis=0) > 0.5  # the tiny truth lives on a 32³ grid over the same box
    assert occupancy[bright].all()
    assert occupancy.mean() < 0.35


def test_the_per_pixel_proposal_draws_what_the_grid_proposal_draws():
    bounds = ((-768.0, 768.0), (-768.0, 768.0), (-900.0, 900.0))
    generator = torch.Generator().manual_seed(3)
    occupancy = (torch.rand((16, 16, 16), generator=generator) > 0.8).float()
    grid = DepthProposal(occupancy, bounds)
    n = 500
    x0, y0 = (torch.rand(n, generator=generator) - 0.5) * 1600, (torch.rand(n, generator=generator) - 0.5) * 1600
    a_x, a_y = (torch.rand(n, generator=generator) - 0.5) * 0.6, (torch.rand(n, generator=generator) - 0.5) * 0.6
    near, far = torch.full((n,), -900.0), torch.full((n,), 900.0)
    packed = PixelProposal.of_rays(grid, x0, y0, a_x, a_y, near, far, chunk=128)  # several chunks
    pixels = torch.randint(n, (300,), generator=generator)
    assert torch.equal(packed.occupancy(pixels), grid.ray_occupancy(x0, y0, a_x, a_y, near, far)[pixels])
    state = generator.get_state()
    z, weights = packed.sample(pixels, near[pixels], far[pixels], 8, generator)
    generator.set_state(state)
    expected = grid.sample(x0[pixels], y0[pixels], a_x[pixels], a_y[pixels], near[pixels], far[pixels], 8, generator)
    assert torch.equal(z, expected[0]) and torch.equal(weights, expected[1])
