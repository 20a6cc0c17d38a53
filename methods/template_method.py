"""Template of a reconstruction method: copy this file to ``methods/<name>.py`` and fill it in.

The registry skips files whose name starts with ``template``, so this one is
never loaded. A copy under another name is found automatically (no list to
edit); ``python -m bench list`` shows it with its parameters and
``python -m bench run --methods <name>`` runs it. Third-party packages can
register the same kind of class through the entry-point group
``bench.methods`` instead of a file here.

What the runner expects from a method:

- ``name`` (unique, used on the command line and in ``--set <name>.key=value``),
  a one-line ``description``, a frozen ``Params`` dataclass whose defaults are
  the paper settings (cite the thesis table in a comment) and ``profiles``
  with overrides for the ``quick`` profile (a few minutes on 2 cores);
- ``reconstruct(problem, progress=...)`` returning a
  :class:`bench.core.problem.Reconstruction` whose ``volumes`` are finite float32
  arrays of shape (problem.n_instants, *problem.eval_grid.shape), indexed
  [z, y, x] on the eval grid. Wrong shapes, NaN or inf are recorded as a
  failed job;
- a ``device: str`` field in ``Params`` if the method can run on a GPU: the
  runner fills it from ``--device``. Methods without one are recorded as cpu.

The runner measures wall and CPU time, peak memory and threads around
``reconstruct`` and computes every metric; the method only reconstructs.

numba kernels with ``cache=True`` belong in an importable module (the
engine's, e.g. :func:`bench.recon.classical.multiplicative_update`, or a
package of your own), not in the plug-in file: the registry loads a plug-in
file under a module name of its own, and numba's cache records the module a
kernel was compiled in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from bench.core.errors import ParameterError
from bench.core.plugins import Method, MonitorCallback
from bench.core.problem import Problem, Reconstruction


@dataclass(frozen=True)
class TemplateParams:
    """Every field is overridable as ``--set template.<field>=<value>``; docstrings are the help text."""

    iterations: int = 100
    """Number of iterations (paper setting; cite the thesis table it comes from)."""
    relaxation: float = 1.0
    """Relaxation factor of each update, dimensionless."""

    def __post_init__(self) -> None:
        # Check ranges here: a ParameterError makes the CLI print one line and exit 2.
        if self.iterations < 1:
            raise ParameterError(f"template.iterations must be at least 1, not {self.iterations}")


class TemplateMethod(Method):
    """One-paragraph summary of the algorithm, with a References section for its paper."""

    name = "template"
    description = "one line shown by 'python -m bench list'"
    Params = TemplateParams
    profiles = {"quick": {"iterations": 5}, "paper": {}}

    def reconstruct(
        self, problem: Problem, *, progress: Callable[[int, int], None] | None = None,
        monitor: MonitorCallback | None = None,
    ) -> Reconstruction:
        """Reconstruct every instant of ``problem`` on ``problem.eval_grid``.

        Inputs: ``problem.images`` (instants, views, h, w) float32, the
        elemental images in ``problem.geometry.view_numbers`` order, already
        binned as ``problem.geometry.binning`` says; ``problem.geometry`` the
        calibrated views (``bench.recon.projector.ShiftAddProjector`` builds the
        shift-and-add system matrix from it); ``problem.times_s``. The problem
        holds no ground truth: the engine scores what you hand it. Call
        ``monitor(iteration, volumes)`` every few iterations and at the last
        one (volumes (instants, nz, ny, nx) on the eval grid, or a function
        returning them, so producing them is not charged to your method's time).

        A typical body::

            start = time.perf_counter()
            log = []
            volumes = np.zeros((problem.n_instants, *problem.eval_grid.shape), np.float32)
            for iteration in range(1, self.params.iterations + 1):
                ...  # update volumes from problem.images
                log.append({"iteration": iteration, "wall_s": time.perf_counter() - start,
                            "instant": 0, "loss": loss})
                if progress is not None:
                    progress(iteration, self.params.iterations)
                if monitor is not None and (iteration % 5 == 0 or iteration == self.params.iterations):
                    monitor(iteration, volumes.copy())
            return Reconstruction(volumes=volumes, history=pd.DataFrame(log),
                                  iterations=self.params.iterations, device="cpu")
        """
        raise NotImplementedError(
            "methods/template_method.py is a template: copy it to methods/<name>.py, set name, "
            "description, Params and profiles, and write the body outlined in this docstring"
        )
