"""FIMic-Bench: classical tomography against neural fields for volumetric MTV with a Fourier Integral Microscope.

The engine's sub-packages, lowest layer first (docs/architecture.md gives the
allowed import directions, which ``tests/test_architecture.py`` enforces):

* :mod:`bench.core`: geometry, optics, the problem a method receives, the truth, parameters,
  declared columns, files, resources, the plug-in contract and registry;
* :mod:`bench.simulation`: flows, beamlets, tags, the synthetic imaging chain, camera and presets;
* :mod:`bench.recon`: the shift-and-add projector, the classical method frame, baselines;
* :mod:`bench.neural`: FluidNeRF fields, encodings, rays, rendering and training;
* :mod:`bench.store`: dataset entries, imported recordings, preprocessing, stored results;
* :mod:`bench.scoring`: the engine's alone: evaluation, normalisation, quality, velocity, features;
* :mod:`bench.report`: the HTML report, its figures and the leaderboard;
* :mod:`bench.run`: plans, jobs, the runner, studies, sweeps, timing and reproductions;
* :mod:`bench.cli`: the command line (``python -m bench``).

The plug-ins (methods, datasets, metrics) live in the repository's ``methods/``,
``datasets/`` and ``metrics/`` folders and install as ``bench.builtin``.
"""

from bench.core.threads import set_environment as _set_thread_environment

_set_thread_environment()  # before torch, numba or BLAS load their runtimes (bench.core.threads)
