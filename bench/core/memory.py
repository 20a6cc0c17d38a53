"""Memory a grid would need, checked against the machine's before any work starts."""

from __future__ import annotations

import os

from bench.core.errors import ParameterError

VOXEL_BYTES = 4  # float32
WORKING_VOLUMES = 3  # besides one volume per instant: the flow map's coordinates, a method's working copies


def physical_memory_bytes() -> int | None:
    """The machine's physical memory in bytes (None where the OS does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def grid_bytes(grid: int, instants: int) -> int:
    """Bytes of the volumes a ``grid``³ eval grid holds at once: one per instant and :data:`WORKING_VOLUMES`."""
    return grid**3 * VOXEL_BYTES * (instants + WORKING_VOLUMES)


def check_grid_memory(grid: int, instants: int, what: str) -> None:
    """A :class:`ParameterError` when a ``grid``³ eval grid cannot fit in this machine's memory."""
    need, have = grid_bytes(grid, instants), physical_memory_bytes()
    if have is not None and need > have:
        raise ParameterError(f"{what}: a {grid}³ grid over {instants} instant(s) needs at least {need / 2**30:.3g} "
                             f"GiB of memory, this machine has {have / 2**30:.3g} GiB; choose a smaller grid")
