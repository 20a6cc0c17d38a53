"""Multiresolution hash encoding: level layout, hash, interpolation, fast path = reference."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from bench.core.errors import ParameterError
from bench.neural import hash_encoding_fast
from bench.neural.hash_encoding import (
    INIT_SCALE,
    HashEncoding,
    HashGridLayout,
    encode_reference,
    init_table,
    resolve_implementation,
)
from bench.neural.hash_encoding_fast import encode_fast, fast_available

needs_fast = pytest.mark.skipif(not fast_available(), reason="compiled hash kernels unavailable")


@pytest.mark.parametrize("levels,coarse,fine,log2_t", [(12, 64, 512, 19), (16, 16, 512, 19), (5, 4, 2048, 14)])
def test_level_resolutions_and_dense_choice_follow_the_formula(levels, coarse, fine, log2_t):
    layout = HashGridLayout(levels, 2, log2_t, coarse, fine)
    b = (fine / coarse) ** (1 / (levels - 1))
    expected = [math.floor(coarse * b**l + 1e-6) for l in range(levels)]
    assert list(layout.resolutions) == expected
    assert layout.resolutions[0] == coarse and layout.resolutions[-1] == fine
    t = 2**log2_t
    assert list(layout.dense) == [(n + 1) ** 3 <= t for n in expected]
    assert list(layout.sizes) == [(n + 1) ** 3 if (n + 1) ** 3 <= t else t for n in expected]
    assert layout.offsets[0] == 0 and np.all(np.diff(layout.offsets) == np.array(layout.sizes[:-1]))


def test_paper_layout_has_two_dense_levels():
    """Table 4.3: 65³ and 78³ vertices fit 2¹⁹ rows; 94³ = 830 584 do not."""
    layout = HashGridLayout(12, 2, 19, 64, 512)
    assert layout.resolutions[:3] == (64, 77, 93)
    assert layout.dense == (True, True) + (False,) * 10
    assert layout.n_output_dims == 24


def expected_row(vertex: np.ndarray, resolution: int, dense: bool, table_size: int) -> np.ndarray:
    """Row of integer vertices (N, 3) in a level's table, with numpy's wrapping uint32 products."""
    if dense:
        side = resolution + 1
        return vertex[:, 0] + vertex[:, 1] * side + vertex[:, 2] * side * side
    with np.errstate(over="ignore"):
        c = vertex.astype(np.uint32)
        h = (c[:, 0] * np.uint32(1)) ^ (c[:, 1] * np.uint32(2654435761)) ^ (c[:, 2] * np.uint32(805459861))
    return h.astype(np.int64) % table_size


def _implementations():
    impls = [encode_reference]
    if fast_available():
        impls.append(encode_fast)
    return impls


@pytest.mark.parametrize("encode", _implementations(), ids=lambda f: f.__name__)
@pytest.mark.parametrize("resolution,log2_t", [(16, 14), (64, 10), (2048, 14)], ids=["dense", "hashed", "large"])
def test_vertex_lookup_and_interpolation_exact_at_grid_vertices(encode, resolution, log2_t):
    """At a vertex the features are that vertex's table row: dense index or uint32 spatial hash."""
    layout = HashGridLayout(1, 2, log2_t, resolution, resolution)
    assert layout.dense[0] == ((resolution + 1) ** 3 <= 2**log2_t)
    rng = np.random.default_rng(resolution)
    table = torch.from_numpy(rng.standard_normal((layout.n_rows, 2)).astype(np.float32))
    table[:, 0] = torch.arange(layout.n_rows, dtype=torch.float32)  # feature 0 names the row
    vertex = rng.integers(0, resolution + 1, size=(300, 3))
    points = torch.from_numpy(vertex.astype(np.float32) / resolution)  # exact: N is a power of two
    got = encode(points, table, layout)
    rows = expected_row(vertex, resolution, layout.dense[0], layout.table_size)
    np.testing.assert_array_equal(got[:, 0].numpy(), rows.astype(np.float32))
    torch.testing.assert_close(got[:, 1], table[torch.from_numpy(rows), 1], rtol=0, atol=1e-6)


@pytest.mark.parametrize("encode", _implementations(), ids=lambda f: f.__name__)
def test_trilinear_interpolation_reproduces_a_linear_field(encode):
    """On a dense level with vertex features f(v) = g·v/N + c the encoding is g·x + c everywhere."""
    n = 8
    layout = HashGridLayout(1, 1, 12, n, n)
    g = np.array([0.3, -1.2, 2.0])
    vertex = np.stack(np.meshgrid(*[np.arange(n + 1)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    table = torch.zeros(layout.n_rows, 1)
    table[torch.from_numpy(expected_row(vertex, n, True, layout.table_size)), 0] = torch.from_numpy(
        (vertex / n @ g + 0.5).astype(np.float32))
    points = torch.rand(500, 3, generator=torch.Generator().manual_seed(2))
    expected = points @ torch.from_numpy(g.astype(np.float32)) + 0.5
    torch.testing.assert_close(encode(points, table, layout)[:, 0], expected, rtol=0, atol=1e-5)


@needs_fast
@pytest.mark.parametrize("features", [2, 3])
def test_fast_path_equals_reference_with_gradients(features):
    layout = HashGridLayout(6, features, 14, 4, 128)
    assert any(layout.dense) and not all(layout.dense)
    gen = torch.Generator().manual_seed(3)
    table = ((torch.rand(layout.n_rows, features, generator=gen) - 0.5) * 2).requires_grad_()
    points = torch.rand(4000, 3, generator=gen)
    points[:10] = torch.tensor([0.0, 1.0, 0.5])  # box faces: the last cell is clamped
    weights = torch.randn(4000, layout.n_output_dims, generator=gen)
    results = []
    for encode in (encode_reference, encode_fast):
        p = points.clone().requires_grad_()
        table.grad = None
        out = encode(p, table, layout)
        (out * weights).sum().backward()
        results.append((out.detach(), table.grad.clone(), p.grad.clone()))
    (ref_out, ref_table, ref_points), (fast_out, fast_table, fast_points) = results
    torch.testing.assert_close(fast_out, ref_out, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast_table, ref_table, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(fast_points, ref_points, rtol=1e-4, atol=1e-4)


@needs_fast
def test_fast_backward_is_deterministic():
    layout = HashGridLayout(4, 2, 12, 8, 64)
    table = init_table(layout).requires_grad_()
    points = torch.rand(20000, 3, generator=torch.Generator().manual_seed(4))
    grads = []
    for _ in range(2):
        table.grad = None
        encode_fast(points, table, layout).sum().backward()
        grads.append(table.grad.clone())
    assert torch.equal(grads[0], grads[1])


def test_table_initialised_uniform_in_pm_1e_4():
    layout = HashGridLayout(12, 2, 14, 16, 256)
    torch.manual_seed(0)
    table = HashEncoding(layout).table.detach()
    assert table.shape == (layout.n_rows, 2)
    assert float(table.abs().max()) <= INIT_SCALE
    assert float(table.std()) == pytest.approx(INIT_SCALE / math.sqrt(3), rel=0.02)


def test_implementation_choice_and_errors(monkeypatch):
    with pytest.raises(ParameterError, match="tcnn"):
        resolve_implementation("tcnn", "cpu")
    with pytest.raises(ParameterError, match="CPU kernel"):
        resolve_implementation("fast", "cuda")
    with pytest.raises(ParameterError, match="implementation"):
        resolve_implementation("magic", "cpu")
    assert resolve_implementation("reference", "cpu") == "reference"
    monkeypatch.setattr(hash_encoding_fast, "fast_available", lambda: False)
    with pytest.warns(RuntimeWarning, match="reference"):
        assert resolve_implementation("auto", "cpu") == "reference"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert resolve_implementation("reference", "cpu") == "reference"


@pytest.mark.parametrize(
    "kwargs",
    [dict(levels=0), dict(features=0), dict(coarse_resolution=600), dict(log2_table_size=3)],
)
def test_bad_layout_raises(kwargs):
    base = dict(levels=12, features=2, log2_table_size=19, coarse_resolution=64, fine_resolution=512)
    with pytest.raises(ParameterError):
        HashGridLayout(**{**base, **kwargs})
