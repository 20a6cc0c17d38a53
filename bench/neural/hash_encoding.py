"""Multiresolution hash encoding (Müller et al. 2022) of points in the unit cube.

Level ``l`` of ``L`` is a grid of resolution ``N_l = ⌊N_min·b^l⌋`` with
``b = exp((ln N_max − ln N_min)/(L − 1))`` (docs/architecture.md §5). A point x ∈ [0, 1]³
falls into the cell ``⌊x·N_l⌋`` (clamped to N_l − 1 so that x = 1 stays in
the last cell); the ``F`` features of its 8 corner vertices are trilinearly
interpolated. A level whose ``(N_l + 1)³`` vertices fit into the table size
``T`` indexes them densely, ``i + j·(N_l + 1) + k·(N_l + 1)²``; a finer level
hashes them, ``(i·π₁ ⊕ j·π₂ ⊕ k·π₃) mod T`` with π = (1, 2654435761,
805459861) and the products taken modulo 2³² (tiny-cuda-nn's uint32
arithmetic, emulated here in int64 with a mask); T is a power of two, so the
final ``mod T`` keeps the low log₂T bits. The tables of all levels are
one parameter of shape (Σ_l size_l, F), level ``l`` at rows ``offset_l`` on,
initialised uniform in ±1e-4.

This module holds the pure-PyTorch reference (CPU or
CUDA, autograd for the table and the points); :mod:`bench.neural.hash_encoding_fast`
holds the compiled CPU kernels, :mod:`bench.neural.hash_grid` the level layout, and :func:`make_hash_encoding` picks one.

References
----------
T. Müller, A. Evans, C. Schied, A. Keller, "Instant neural graphics
primitives with a multiresolution hash encoding", ACM TOG 41(4), 2022.
"""

from __future__ import annotations

import warnings

import torch
from torch import nn

from bench.core.errors import ParameterError
from bench.neural.hash_grid import PRIMES, UINT32_MASK, HashGridLayout

INIT_SCALE = 1e-4
IMPLEMENTATIONS = ("auto", "reference", "fast", "tcnn")


def _axis_terms(cell: torch.Tensor, resolution: int, dense: bool) -> torch.Tensor:
    """Per-axis index terms (N, 3, 2) of the vertex planes ``cell`` and ``cell + 1`` (int64).

    A vertex (i, j, k) has the row Σ of its axes' terms (dense: i, j·(N + 1),
    k·(N + 1)²) or their XOR (hashed: (i·π₁) mod 2³², (j·π₂) mod 2³², …).
    """
    planes = cell[:, :, None] + torch.tensor([0, 1], device=cell.device)
    if dense:
        side = resolution + 1
        return planes * torch.tensor([1, side, side * side], device=cell.device)[None, :, None]
    return (planes * torch.tensor(PRIMES, device=cell.device)[None, :, None]) & UINT32_MASK


def encode_reference(points: torch.Tensor, table: torch.Tensor, layout: HashGridLayout) -> torch.Tensor:
    """Hash-grid features (N, L·F) of ``points`` (N, 3) in [0, 1]³, pure PyTorch.

    Differentiable with respect to ``table`` and ``points`` (the cell choice is
    piecewise constant; the interpolation weights carry the point gradient).
    Corner c of a cell has bit 0 for x, bit 1 for y, bit 2 for z. The rows of
    all levels are gathered in one ``index_select``, whose backward is one
    scatter into one table-sized gradient.
    """
    rows, weights = [], []
    for n, dense, offset in zip(layout.resolutions, layout.dense, layout.offsets):
        scaled = points * n
        cell = torch.clamp(torch.floor(scaled.detach()), 0, n - 1)
        frac = scaled - cell
        t = _axis_terms(cell.to(torch.int64), n, dense)
        tx, ty, tz = t[:, 0, None, None, :], t[:, 1, None, :, None], t[:, 2, :, None, None]
        key = tx + ty + tz if dense else (tx ^ ty ^ tz) & (layout.table_size - 1)
        rows.append(key.reshape(-1, 8) + offset)
        w = torch.stack([1 - frac, frac], dim=-1)  # (N, 3, 2): weights of the lower and upper plane
        weights.append((w[:, 2, :, None, None] * w[:, 1, None, :, None] * w[:, 0, None, None, :]).reshape(-1, 8))
    rows_all = torch.stack(rows, dim=1)  # (N, L, 8)
    features = table.index_select(0, rows_all.reshape(-1)).reshape(*rows_all.shape, layout.features)
    encoded = (torch.stack(weights, dim=1)[..., None] * features).sum(dim=2)  # (N, L, F)
    return encoded.reshape(points.shape[0], layout.n_output_dims)


def init_table(layout: HashGridLayout, generator: torch.Generator | None = None) -> torch.Tensor:
    """Feature table (Σ sizes, F) drawn uniform in ±1e-4 (Müller et al. 2022)."""
    table = torch.empty(layout.n_rows, layout.features)
    table.uniform_(-INIT_SCALE, INIT_SCALE, generator=generator)
    return table


class HashEncoding(nn.Module):
    """Multiresolution hash encoding of points (N, 3) in [0, 1]³ → features (N, L·F).

    ``implementation`` is ``"reference"`` (pure PyTorch) or ``"fast"`` (the
    compiled CPU kernels of :mod:`bench.neural.hash_encoding_fast`); both use
    the same table, so a state dict moves between them.
    """

    def __init__(self, layout: HashGridLayout, implementation: str = "reference") -> None:
        super().__init__()
        if implementation not in ("reference", "fast"):
            raise ParameterError(f"HashEncoding implementation must be 'reference' or 'fast', not {implementation!r}")
        self.layout = layout
        self.implementation = implementation
        self.table = nn.Parameter(init_table(layout))

    @property
    def n_output_dims(self) -> int:
        return self.layout.n_output_dims

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if self.implementation == "fast":
            from bench.neural.hash_encoding_fast import encode_fast

            return encode_fast(points, self.table, self.layout)
        return encode_reference(points, self.table, self.layout)


class TcnnHashEncoding(nn.Module):
    """tiny-cuda-nn's fused HashGrid on CUDA, float32 output.

    tiny-cuda-nn places level vertices at x·(N_l − 1) + ½ rather than x·N_l,
    so its features differ in detail from the reference; the level count,
    table size and resolutions are the same.
    """

    def __init__(self, layout: HashGridLayout, seed: int = 0) -> None:
        super().__init__()
        import tinycudann as tcnn

        self.layout = layout
        self.encoding = tcnn.Encoding(
            3,
            {
                "otype": "HashGrid",
                "n_levels": layout.levels,
                "n_features_per_level": layout.features,
                "log2_hashmap_size": layout.log2_table_size,
                "base_resolution": layout.coarse_resolution,
                "per_level_scale": layout.per_level_scale,
            },
            seed=seed,
            dtype=torch.float32,
        )

    @property
    def n_output_dims(self) -> int:
        return self.layout.n_output_dims

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.encoding(points).float()


def tcnn_available() -> bool:
    """Whether the ``tinycudann`` bindings import."""
    try:
        import tinycudann  # noqa: F401
    except Exception:  # any failure to load the bindings means: not usable
        return False
    return True


def check_implementation(implementation: str, device: str) -> None:
    """Raise :class:`ParameterError` if ``implementation`` cannot run on ``device`` (compiles nothing)."""
    if implementation not in IMPLEMENTATIONS:
        raise ParameterError(f"implementation must be one of {', '.join(IMPLEMENTATIONS)}, not {implementation!r}")
    cuda = device.startswith("cuda")
    if implementation == "tcnn":
        if not cuda:
            raise ParameterError("implementation=tcnn needs device=cuda; use fast or reference on the CPU")
        if not tcnn_available():
            raise ParameterError("implementation=tcnn: tinycudann does not import; install it or use reference")
    if implementation == "fast" and cuda:
        raise ParameterError("implementation=fast is the CPU kernel; on cuda use tcnn or reference")


def resolve_implementation(implementation: str, device: str) -> str:
    """The concrete implementation for ``implementation`` on ``device``.

    ``auto`` is ``tcnn`` on CUDA when tiny-cuda-nn imports, else ``reference``
    on CUDA and ``fast`` on the CPU. ``fast`` (asked for or chosen) becomes
    ``reference``, with a warning, when the compiled kernels cannot be built.
    """
    check_implementation(implementation, device)
    if implementation == "auto":
        if device.startswith("cuda"):
            return "tcnn" if tcnn_available() else "reference"
        implementation = "fast"
    if implementation == "fast":
        from bench.neural.hash_encoding_fast import fast_available

        if not fast_available():
            warnings.warn("compiled hash-encoding kernels unavailable; using the pure-PyTorch reference",
                          RuntimeWarning, stacklevel=2)
            return "reference"
    return implementation


def make_hash_encoding(layout: HashGridLayout, implementation: str, seed: int = 0) -> nn.Module:
    """The hash encoding of a resolved ``implementation`` (see :func:`resolve_implementation`).

    The table of ``reference``/``fast`` is drawn from the global torch RNG;
    tiny-cuda-nn draws its own from ``seed``.
    """
    if implementation == "tcnn":
        return TcnnHashEncoding(layout, seed)
    return HashEncoding(layout, implementation)
