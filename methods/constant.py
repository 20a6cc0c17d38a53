"""Baseline: a constant volume carrying the measured mean intensity (bench/recon/baselines.py)."""

from bench.recon.baselines import ConstantBase


class Constant(ConstantBase):
    name = "constant"
    description = "baseline: every voxel equal, projections carrying the measured total intensity"
