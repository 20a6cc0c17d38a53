"""Baseline: back-projection of the centre view alone, a z-smear along the optical axis (bench/recon/baselines.py)."""

from bench.recon.baselines import BackProjectionBase, BackProjectionParams
from dataclasses import dataclass


@dataclass(frozen=True)
class ZSmearParams(BackProjectionParams):
    views: str = "10"
    """The one view smeared along its rays (view 10: the optical axis)."""


class ZSmear(BackProjectionBase):
    name = "zsmear"
    description = "baseline: the centre view (10) smeared along z, i.e. back-projection of one view"
    Params = ZSmearParams
