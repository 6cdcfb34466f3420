"""scipy's Levenberg-Marquardt on the plain-numpy model: a ``microfit bench --baseline``.

``microfit bench --baseline benchmarks/scipy_baseline.py:scipy_lm`` puts
``scipy.optimize.least_squares(method="lm")`` (2-point finite-difference Jacobian, its
default) on the Pareto plot, fitted to the same tables as microfit's rows, with the same log
loss and log floor, from microfit's own grid start (not timed: the row times the solve
only, which favours scipy). Isotropic GGX with Schlick RGB F0 (the bench's ``iso`` model).
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import least_squares

from benchmarks.numpy_model import LogResidualProblem, NumpyBRDF  # noqa: E402

from microfit import Model  # noqa: E402
from microfit.fitting.internals import best_start, host_terms  # noqa: E402

_MODEL = Model()


def grid_start(table):
    """The start microfit's grid initialisation picks for ``table`` (:func:`best_start`)."""
    return best_start(table, _MODEL)


def scipy_lm(table, truth):
    """``{"label", "params", "wall_s"}`` of scipy-lm on ``table`` (``truth`` is unused)."""
    eps = host_terms(table, "log", None)[0]  # microfit's log floor
    problem = LogResidualProblem(NumpyBRDF("ggx"), table.wi, table.wo, table.values, eps=eps)
    x0 = problem.to_x(grid_start(table))
    t0 = time.perf_counter()
    sol = least_squares(problem.residual, x0, method="lm")
    wall = time.perf_counter() - t0
    p = problem.params(sol.x)
    return {"label": "scipy lm (numpy model)", "wall_s": wall,
            "params": {"alpha": float(p["alpha"]), "f0": np.asarray(p["f0"], float)}}
