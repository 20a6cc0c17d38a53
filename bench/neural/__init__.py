"""FluidNeRF neural fields for the FIMic (thesis §3.1, docs/architecture.md §5).

A field E(x, y, z, t) ≥ 0 (:mod:`~bench.neural.field`: position encoded by a
multiresolution hash grid, :mod:`~bench.neural.hash_encoding` and its compiled
CPU kernels :mod:`~bench.neural.hash_encoding_fast`, or Fourier features,
:mod:`~bench.neural.fourier_encoding`; normalised time concatenated; ReLU MLP)
is rendered along the orthographic rays of the elemental-image pixels
(:mod:`~bench.neural.rays`) as a line integral (:mod:`~bench.neural.render`)
and trained against the measured pixels (:mod:`~bench.neural.train`). The
method plug-ins ``methods/hash.py`` and ``methods/fourier.py`` build on
:mod:`~bench.neural.method`; ``methods/flowfield.py`` warps one scalar field
by a smooth displacement per instant (:mod:`~bench.neural.motion`).
"""

from bench.neural.field import NeuralField, seeded_field
from bench.neural.fourier_encoding import FourierEncoding
from bench.neural.hash_encoding import HashEncoding, make_hash_encoding, resolve_implementation
from bench.neural.hash_grid import HashGridLayout
from bench.neural.method import FieldParams, NeuralMethod
from bench.neural.train import TrainingData, TrainingDiverged, TrainingParams, train_field

__all__ = [
    "FieldParams", "FourierEncoding", "HashEncoding", "HashGridLayout", "NeuralField", "NeuralMethod",
    "TrainingData", "TrainingDiverged", "TrainingParams", "make_hash_encoding", "resolve_implementation",
    "seeded_field", "train_field",
]
