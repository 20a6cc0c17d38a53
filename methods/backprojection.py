"""Baseline: normalised unweighted back-projection of all views (the floor; bench/recon/baselines.py)."""

from bench.recon.baselines import BackProjectionBase


class BackProjection(BackProjectionBase):
    name = "backprojection"
    description = "baseline: normalised unweighted back-projection Σ Aₙᵀbₙ / Σ Aₙᵀ1 (views: all, or a subset)"
