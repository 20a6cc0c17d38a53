"""SART: simultaneous algebraic reconstruction, one view block at a time (Andersen & Kak 1984).

The update and its start are the engine's (:mod:`bench.recon.sart`), shared
with ``mte_sart``; the frame, held-out stopping included, is
:mod:`bench.recon.classical`.
"""

from __future__ import annotations

from bench.recon.sart import SARTParams, SARTUpdate


class SART(SARTUpdate):
    name = "sart"
    description = "Simultaneous ART per view block, non-negative (Andersen & Kak 1984)"
    Params = SARTParams
    profiles = {"quick": {"iterations": 40}, "paper": {}}  # most iterations: the held-out pixels stop it
