"""Least-squares fitting of a :class:`microfit.Model` to a :class:`MeasurementTable`.

:func:`fit` checks its inputs, prepares the table once (:mod:`._problem`), picks starts from
a data-driven grid (:mod:`._init`), runs the solver (:mod:`._solver`) coarse to fine with a
small multi-start, and assesses the solution (:mod:`._assess`) independently of the solver's
own flag.

The default solver ``"lm"`` is Levenberg-Marquardt on the normal equations
(:mod:`._solver.lm`): one pass over the data per step, with ``J^T J`` built from the
structurally nonzero Jacobian columns only. optimistix's Levenberg-Marquardt
(``"optimistix-lm"``), Gauss-Newton, Dogleg and BFGS are selectable; at N = 10^5 they take
2-3x as many passes (benchmarks/results/fit.md).

References
----------
K. Levenberg (1944), D. Marquardt (1963); K. Madsen, H. B. Nielsen, O. Tingleff, "Methods
for Non-Linear Least Squares Problems", 2nd ed., DTU 2004; optimistix (P. Kidger),
``optx.least_squares``.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..data import MeasurementTable
from ..model import Model
from .. import cache
from ..solve import delta_covariance
from ._assess import assess
from ._family import family_of
from .diagnostics import FitDiagnostics
from ._init import (GRID_ALPHAS, GRID_ROWS, grid_minima, grid_starts_jit, grid_table,
                    stack_candidates)
from ._layout import Layout, as_fixed, layout_for, pack_jit
from ._problem import COARSE_SIZE, LOG_FLOOR, Chunks, prepare, prepare_chunks, subsample
from ._residual import objective_jit
from ._solver import MAX_STEPS_CODES, SOLVERS, SUCCESS, Limits, solve, solve_chunks
from ._solver.lm import ATOL, DAMPING, RTOL
from .losses import LOSSES, downweighted, robust_start
from .result import FitResult

__all__ = ["fit", "SOLVERS", "ConvergenceWarning", "Layout", "COARSE_SIZE", "LOG_FLOOR",
           "GRID_ALPHAS"]

#: A fit from a user's ``init`` is a local minimum when a grid start's objective is below this
#: fraction of the solution's (on the grid's subsample; a factor 2 is far outside the noise of
#: a 512-sample objective, and far inside the factor 365 of the case found by the stress).
LOCAL_MINIMUM_RATIO = 0.5

#: Initial damping of ``"lm"`` in the refine on the whole table.
REFINE_DAMPING = 1e-8

#: Steps a further start (after the best grid start) gets before it is compared with the best.
PROBE_STEPS = 16

#: Solver steps between two convergence checks.
CHUNK_STEPS = 48


class ConvergenceWarning(UserWarning):
    """The fit did not converge (its diagnostics say why)."""


@dataclass(frozen=True)
class _Options:
    """The options of one :func:`fit` (see its docstring)."""

    loss: str
    solver: str
    starts: int
    coarse: object
    dtype: object
    rtol: float
    atol: float
    max_steps: int
    log_floor: object
    cauchy_c: object
    seed: int
    step_tol: float
    refine_steps: int


def _check_inputs(table, model, loss, solver, dtype):
    if not isinstance(table, MeasurementTable):
        raise TypeError(f"table must be a MeasurementTable, got {type(table).__name__}")
    if not isinstance(model, Model):
        raise TypeError(f"model must be a microfit.Model, got {type(model).__name__}")
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}; valid: {', '.join(map(repr, LOSSES))}")
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; valid: {', '.join(map(repr, SOLVERS))}")
    if dtype not in ("float64", "float32"):
        raise ValueError(f"unknown dtype {dtype!r}; valid: 'float64', 'float32'")


# ---------------------------------------------------------------------- the API
def fit(
    table,
    model,
    loss="log",
    fix=None,
    *,
    solver="lm",
    init=None,
    starts=3,
    coarse=COARSE_SIZE,
    dtype="float64",
    rtol=RTOL,
    atol=ATOL,
    max_steps=256,
    log_floor=None,
    robust_scale=None,
    seed=0,
    step_tol=0.01,
    refine_steps=4,
    strict=False,
):
    """Fit ``model`` to ``table`` by nonlinear least squares.

    Parameters
    ----------
    table : MeasurementTable
    model : Model
    loss : {"log", "relative", "cosine", "sigma", "robust"}
        See :mod:`microfit.fitting.losses` for the noise model each one matches.
    fix : dict, optional
        Parameters held fixed, e.g. ``{"f0": 0.04, "rotation": 0.0}``.
    solver : {"lm", "optimistix-lm", "gauss-newton", "dogleg", "bfgs"}
        ``"lm"``: microfit's Levenberg-Marquardt on the normal equations (one data pass per
        step); the others are optimistix's solvers.
    init : dict, optional
        A starting point (constrained values, as :meth:`Model.params` takes alpha/f0/...);
        default: a data-driven grid initialisation.
    starts : int
        How many distinct local minima of the grid objective
        (:func:`microfit.fitting._init.grid_minima`; one start per basin, so a unimodal
        problem gets one) are refined on the coarse subsample. The best grid start is solved
        to convergence; each further one gets ``PROBE_STEPS`` steps and is abandoned
        (``diagnostics.starts[i]["abandoned"]``) if it is still worse than the best so far.
    coarse : int or None
        Subsample size of the coarse stage (tables larger than this are fitted coarse to
        fine); ``None`` fits the whole table from the start.
    dtype : {"float64", "float32"}
    rtol, atol, max_steps : solver tolerances and step cap.
    log_floor : float or array, optional
        ``eps`` of the log residual (per channel): below it residuals become absolute
        rather than relative. Default ``LOG_FLOOR = 1e-6`` times each channel's largest
        value (a median-based floor failed on specular tables whose median is ~1e-17).
    robust_scale : float, optional
        Cauchy scale ``c`` of the robust loss, in units of the normalised residual (standard
        deviations with sigma columns, log units without); default from
        :func:`microfit.fitting.losses.robust_start` (2.385 times the MAD-based standard
        deviation around a trimmed fit, which is also the robust fit's start).
    seed : int
        Seed of the coarse stage's and the grid's subsamples.
    step_tol : float
        Convergence check: the remaining Gauss-Newton step must be below ``step_tol``
        standard errors for every free parameter.
    refine_steps : int
        For solvers other than ``"lm"``: Gauss-Newton steps on the whole table after the
        coarse stage (more only if needed). ``"lm"`` refines with itself, nearly undamped,
        and stops as soon as the convergence check holds.
    strict : bool
        Raise :class:`RuntimeError` instead of warning when the fit did not converge.

    Returns
    -------
    FitResult
    """
    _check_inputs(table, model, loss, solver, dtype)
    t_start = time.perf_counter()
    fixed = as_fixed(model, fix, table.n_channels)
    layout = layout_for(model, fixed, table.n_channels)
    if layout.size == 0:
        raise ValueError("every parameter is fixed: nothing to fit")

    if loss == "robust" and robust_scale is None:  # a start and scale the outliers don't set
        def fit_log(rows, start):
            return _public(fit(rows, model, "log", fix, solver=solver, init=start,
                               starts=starts, coarse=coarse, dtype=dtype, rtol=rtol, atol=atol,
                               max_steps=max_steps, log_floor=log_floor, seed=seed,
                               step_tol=step_tol).params, model)

        start = robust_start(table, model, fit_log, log_floor)
        robust_scale, init = start.scale, start.init

    x64 = dtype == "float64"
    options = _Options(loss=loss, solver=solver, starts=starts, coarse=coarse,
                       dtype=jnp.float64 if x64 else jnp.float32, rtol=rtol, atol=atol,
                       max_steps=max_steps, log_floor=log_floor, cauchy_c=robust_scale,
                       seed=seed, step_tol=float(step_tol), refine_steps=refine_steps)
    with jax.enable_x64(x64):
        result = _fit_impl(table, model, fixed, layout, init, options)
    diagnostics = result.diagnostics
    if loss == "robust":
        diagnostics.robust_downweighted = downweighted(
            table, model, _public(result.params, model), robust_scale, log_floor)
    diagnostics.wall_time_s = time.perf_counter() - t_start
    if not diagnostics.converged:
        message = f"fit did not converge: {diagnostics.message}"
        if strict:
            raise RuntimeError(message)
        warnings.warn(message, ConvergenceWarning, stacklevel=2)
    return result


def _public(params, model):
    """The keyword arguments of :meth:`Model.params` from a result's parameter dict."""
    names = model.param_names + model.optional_param_names
    return {k: np.asarray(v) for k, v in params.items() if k in names}


class _Solver:
    """The solver calls of one fit: static configuration, tolerances, the check."""

    def __init__(self, model, layout, options, absolute, family=None):
        self.layout = layout
        self.options = options
        self.static = dict(model=model, layout=layout, loss=options.loss,
                           step_tol=options.step_tol, absolute=absolute)
        self.family = family  # (the shared chunk program of compare's variants, or None)
        self.tol = (np.asarray(options.rtol, options.dtype),
                    np.asarray(options.atol, options.dtype))

    def run(self, z0, problem, max_steps=None, damping=DAMPING, solver=None):
        """One solve of at most ``max_steps`` (default the fit's) steps.

        ``"lm"`` runs :func:`~._solver.solve_chunks` (its loop on the host, one compiled
        chunk program for every row count, step cap and damping); the optimistix solvers
        run inside one program, the step cap as data (one program for every cap).
        """
        solver = solver or self.options.solver
        max_steps = self.options.max_steps if max_steps is None else int(max_steps)
        limits = Limits(*self.tol, np.asarray(max_steps, np.int32),
                        np.asarray(damping, self.options.dtype))
        z0 = np.asarray(z0, self.options.dtype)
        if isinstance(problem, Chunks):
            # Measured (a cold brushed-aluminium fit, 2,320 rows, aniso): the loop on the host
            # compiles only the chunk's normal equations, 15 s of compiling where the loop
            # inside a program (for one chunk) took 23 s; warm fits within ~20 ms of it.
            return solve_chunks(limits, z0, problem, family=self.family, **self.static)
        static = dict(self.static, solver=solver, max_steps=None)  # the cap is limits' (data)
        out = cache.call(solve, static, limits, z0, problem)
        return jax.device_get(out)  # one host transfer; everything after it reads numpy

    def converged(self, out, table):
        return assess(out, table, self.layout, self.options.step_tol,
                      allow_max_steps=True).converged

    def chunked(self, z0, problem, table, max_steps):
        """Run the solver in chunks of ``CHUNK_STEPS``, stopping at the first chunk after
        which the statistical convergence check holds (or the solver converges by its own
        criterion); returns ``(output, steps)``.

        This stops a solver that crawls towards a parameter on a bound (where the transform's
        derivative vanishes and convergence is only linear) as soon as the free parameters
        have converged, instead of after ``max_steps``.
        """
        chunk = min(CHUNK_STEPS, self.options.max_steps)
        total, z = 0, z0
        while True:
            out = self.run(z, problem, max_steps=chunk)
            total += int(out.steps)
            code = int(out.code)
            if code == SUCCESS or total >= max_steps:
                break
            if code not in MAX_STEPS_CODES:  # a failure other than the step cap
                break
            if self.converged(out, table):
                break
            z = out.z
        return out, total


def _problem(table, fixed, options):
    """The prepared ``table`` for the fit's solver: :class:`~._problem.Chunks` for ``"lm"``
    (programs of one chunk, whatever the row count), one padded problem for the optimistix
    solvers (whose loop is inside one program)."""
    args = (table, options.loss, fixed, options.log_floor, options.cauchy_c, options.dtype)
    return prepare_chunks(*args) if options.solver == "lm" else prepare(*args, pad=True)


def _starts(stage_table, model, fixed, layout, init, options, diagnostics, family=None):
    """The grid's problem, starts and objectives, and the candidates to solve from (the grid
    always :data:`~._init.GRID_ROWS` rows, padded: one program for every table; with a
    :class:`~._family.Family`, the family's program with its extra entries held)."""
    grid = prepare(grid_table(stage_table, options.seed), options.loss, fixed,
                   options.log_floor, options.cauchy_c, options.dtype, pad=GRID_ROWS)
    if family is None:
        rough = stack_candidates(model, fixed, options.dtype)
        static = dict(model=model, layout=layout, loss=options.loss)
    else:
        rough = stack_candidates(family.model, fixed, options.dtype, diffuse_on=model.diffuse)
        static = dict(model=family.model, layout=family.layout, loss=options.loss)
    zs, objs = cache.call(grid_starts_jit, static, rough, grid)
    zs, objs = jax.device_get((zs, objs))
    if family is not None:  # the variant's candidates and entries
        zs, objs = zs[family.candidates][:, family.own], objs[family.candidates]
    objs = np.nan_to_num(objs, nan=np.inf)
    if init is not None:
        init = dict(init)
        for name in layout.names:
            if name not in init:
                raise ValueError(f"init is missing {name!r} (free parameters: {layout.names})")
        values = {name: np.asarray(init[name], options.dtype) for name in layout.names}
        candidates = [np.asarray(cache.call(pack_jit, dict(layout=layout), values))]
    else:
        # The best `starts` distinct minima of the grid (one per basin).
        minima = grid_minima(model, objs)
        diagnostics.grid_minima = len(minima)
        candidates = [np.asarray(zs[i]) for i in minima[: max(1, options.starts)]]
    return grid, zs, objs, candidates


class StartRun(NamedTuple):
    """The solve from one start of a multi-start fit."""

    objective: float
    output: object
    """The solver's :class:`~._solver.SolveOutput`."""
    steps: int
    abandoned: bool
    """Stopped after its probe: still worse than the best start."""


def _multi_start(solver, candidates, problem, stage_table, options):
    """Solve from each candidate; returns their :class:`StartRun`, best first."""
    runs = []
    for i, cand in enumerate(candidates):
        z0 = np.asarray(cand, options.dtype)
        if i == 0:
            out, n = solver.chunked(z0, problem, stage_table, options.max_steps)
            runs.append(StartRun(float(out.rss), out, n, False))
            continue
        # Further starts get a short probe first: one still worse than the best converged
        # start after it is abandoned (a start crawling along a bound towards a local
        # minimum would otherwise take hundreds of steps).
        out = solver.run(z0, problem, max_steps=min(PROBE_STEPS, options.max_steps))
        n = int(out.steps)
        best_obj = min(run.objective for run in runs)
        worse = not (float(out.rss) < best_obj)
        if int(out.code) != SUCCESS and not worse and n < options.max_steps:
            out, more = solver.chunked(out.z, problem, stage_table, options.max_steps - n)
            n += more
        runs.append(StartRun(float(out.rss), out, n, int(out.code) != SUCCESS and worse))
    runs.sort(key=lambda run: run.objective if np.isfinite(run.objective) else np.inf)
    return runs


def _refine(solver, best, table, fixed, options):
    """The coarse solution refined on the whole table; returns ``(output, steps)``.

    A few Gauss-Newton steps from the coarse solution, which is already within its (larger)
    statistical error of the answer; the full solver runs only if the convergence check is
    not met after them.
    """
    problem = _problem(table, fixed, options)
    if options.solver == "lm":  # stops as soon as the Gauss-Newton step is negligible
        # Nearly undamped: the coarse solution is already in the quadratic region.
        out = solver.run(best.z, problem, damping=REFINE_DAMPING)
    else:
        out = solver.run(best.z, problem, solver="gauss-newton",
                         max_steps=options.refine_steps)
    steps = int(out.steps)
    if not solver.converged(out, table):
        out, n = solver.chunked(out.z, problem, table, options.max_steps)
        steps += n
    return out, steps


def _local_minimum_message(model, layout, fixed, grid, zs, objs, z, options):
    """A message if the solution from a user's ``init`` is a local minimum, else ``None``.

    From a user's start the solver converges to whatever minimum is nearest. A grid start
    that is already much better than the solution (on the grid's subsample) proves that a
    better minimum exists.
    """
    solution = float(cache.call(objective_jit, dict(model=model, layout=layout,
                                                       loss=options.loss),
                                   jnp.asarray(z, options.dtype), grid))
    if not objs.min() < LOCAL_MINIMUM_RATIO * solution:
        return None
    best_grid = layout.unpack(jnp.asarray(zs[int(np.argmin(objs))]), fixed)
    where = ", ".join(f"{k}={float(np.asarray(best_grid[k]).ravel()[0]):.4g}"
                      for k in ("alpha", "alpha_x") if k in best_grid)
    return (
        f"a local minimum: the data-driven grid start ({where}) already has "
        f"{solution / objs.min():.3g}x lower objective than the solution reached "
        f"from init; fit without init (or with it as one of several starts)"
    )


def _fit_impl(table, model, fixed, layout, init, options):
    diagnostics = FitDiagnostics(solver=options.solver, loss=options.loss,
                                 dtype=np.dtype(options.dtype).name, n_free=layout.size)
    compile_before = cache.COMPILE_STATS["seconds"]
    use_coarse = options.coarse is not None and table.n_samples > options.coarse
    stage_table = subsample(table, options.coarse, options.seed) if use_coarse else table

    problem = _problem(stage_table, fixed, options)
    family = (family_of(model, layout, fixed, table.n_channels) if options.solver == "lm"
              else None)
    grid, zs, objs, candidates = _starts(stage_table, model, fixed, layout, init, options,
                                         diagnostics, family)
    start = layout.unpack(jnp.asarray(candidates[0]), fixed)  # the report's "init" column
    diagnostics.init = {k: np.asarray(start[k], np.float64).tolist() for k in layout.names}
    solver = _Solver(model, layout, options, absolute=table.sigma is not None, family=family)
    runs = _multi_start(solver, candidates, problem, stage_table, options)
    best = runs[0].output
    diagnostics.starts = [
        {"objective": float(run.objective), "steps": int(run.steps),
         "result": int(run.output.code), "abandoned": run.abandoned}
        for run in runs
    ]
    steps = sum(int(run.steps) for run in runs)
    if use_coarse:
        t0 = time.perf_counter()
        best, n = _refine(solver, best, table, fixed, options)
        steps += n
        jax.block_until_ready(best)
        diagnostics.refine_s = time.perf_counter() - t0
    diagnostics.coarse_to_fine = bool(use_coarse)
    compile_s = cache.COMPILE_STATS["seconds"] - compile_before
    check = assess(best, table, layout, options.step_tol, allow_max_steps=True,
                   model=model, fixed=fixed, options=options, diagnostics=diagnostics)
    converged, message = check.converged, check.message
    diagnostics.at_bound = check.at_bound
    if converged and init is not None:
        local = _local_minimum_message(model, layout, fixed, grid, zs, objs, check.z, options)
        if local is not None:
            converged, message = False, local

    cov = delta_covariance(check.cov_z, best.dpdz)
    diagnostics.update(
        converged=converged,
        message=message,
        solver_result=int(check.code),
        steps=int(steps),
        final_steps=int(check.n_steps),
        objective=float(check.rss),
        residual_rms=float(math.sqrt(check.rss)),
        n_samples=table.n_samples,
        n_channels=table.n_channels,
        gauss_newton_step_in_stderr=check.max_step_in_sd,
        covariance="absolute (sigma given)" if check.absolute
        else "scaled by the residual variance",
        robust_scale=None if options.cauchy_c is None else float(options.cauchy_c),
        compile_time_s=float(compile_s),
    )
    return FitResult.build(model, layout, check.z, cov, fixed, table, diagnostics,
                           values=best.values)
