"""``fit_batch`` on the solver core's lane engine (:mod:`microfit.solve.lanes`).

When a batch is one the texel engine solves the same way as the general engine of
:mod:`.batch` (equally sized tables, the log loss with the default floor, Schlick Fresnel, no
fixed parameters, no sigma or weights, no multiple-scattering lobe, microfit's LM), the
tables are stacked into arrays in one go and fitted by :func:`microfit.solve.run_lanes`. The
engine gives the parameters; the assessment of every table is then the general engine's
(:func:`._assess.assess`), computed for the whole stack at once:

1. the general engine's pool program linearises the log residual of every table at its
   solution in the solver's unconstrained variables ``z`` (:mod:`microfit.params`):
   ``J^T J``, ``J^T r`` and ``r^T r`` by its own residual and normal equations
   (:func:`~._solver.stacked_terms_at` on the stacked, padded :class:`~._problem.Problem`);
2. the verdict of every entry point (:func:`microfit.solve.judge`), batched over tables:
   entries on a bound, rank and condition, the Laplace covariance (``dof`` from the floor
   weights), the convergence rule, and the delta method to the constrained parameters;
3. under ``engine="auto"``, the tables that fail the rule are solved again by the general
   engine (:func:`microfit.fitting.batch.fit_batch`'s pool of lanes) and their solutions
   linearised and assessed in the same way (:func:`linearise_stacked`);
4. the tables that still fail are assessed one by one with :func:`._assess.assess` itself,
   for its message (they are few; the verdict is the same).

The texel engine bounds ``alpha`` below at ``1e-3`` where the general engine allows
``1e-4``: a table whose fitted roughness sits on that bound is not converged on the texel
engine (so ``engine="auto"`` solves it again with the general engine) and says so.

References
----------
A. Przybylski et al., "Gpufit: An open-source toolkit for GPU-accelerated curve fitting",
Sci. Rep. 7, 2017 (many small fits in lanes). D. A. Belsley, E. Kuh, R. E. Welsch,
*Regression Diagnostics*, 1980 (the equilibrated condition number).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from ..params import SPECS, to_unconstrained
from ..solve import SolverConfig, delta_covariance, judge, run_lanes
from ..solve.constants import LANE_ALPHA_MIN, MAX_STEPS_CODES, SUCCESS
from ..solve.verdict import floor_weights, max_vif, take
from .. import cache
from ._assess import assess, on_bound
from ._layout import layout_for
from ._problem import MIN_TABLES, bucket_size, prepare_stacked
from ._solver import POOL, stacked_terms_at

__all__ = ["ENGINES", "COMPILE_SECONDS", "TEXEL_ALPHA_MIN", "unsupported", "StackedTables",
           "stack_tables", "TexelBatch", "LaneSolution", "fit_texel_batch", "linearise_stacked",
           "take_rows", "canonical_axes", "StackedAssessment", "assess_stacked", "assess_one"]

#: The engines :func:`microfit.fit_batch` can run: ``auto`` picks ``texels`` when the batch
#: allows it (:func:`unsupported`), else ``general``.
ENGINES = ("auto", "general", "texels")


class _CompileSeconds:
    """Seconds of XLA backend compilation in this process, from jax's monitoring events
    (the texel engine's programs are jitted by :mod:`microfit.solve`, not through
    :mod:`._compile`); the listener is registered on first use."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.seconds = 0.0
        self.registered = False

    def _listen(self, event, duration, **_):
        if event == self.EVENT:
            self.seconds += duration

    def total(self):
        if not self.registered:
            jax.monitoring.register_event_duration_secs_listener(self._listen)
            self.registered = True
        return self.seconds


#: Backend compile seconds so far (``COMPILE_SECONDS.total()``).
COMPILE_SECONDS = _CompileSeconds()

#: The texel engine's lower bound of every alpha (:data:`microfit.solve.constants.LANE_ALPHA_MIN`).
TEXEL_ALPHA_MIN = LANE_ALPHA_MIN


def unsupported(tables, model, loss, fix, solver, log_floor):
    """Why the texel engine cannot fit this batch as the general engine would, or ``None``.

    ``tables`` are already checked to be of equal size and channels.
    """
    first = tables[0]
    if loss != "log":
        return f"loss={loss!r} (the texel engine fits the log loss)"
    if solver != "lm":
        return f"solver={solver!r} (the texel engine is a Levenberg-Marquardt of its own)"
    if fix:
        return "fixed parameters " + ", ".join(sorted(fix))
    if log_floor is not None:
        return "a log_floor other than the default"
    if model.fresnel != "schlick":
        return f"fresnel={model.fresnel!r} (the texel engine fits Schlick F0)"
    if model.multiscatter:
        return "multiscatter=True (its lobe is not affine in F0, as the engine's start needs)"
    if first.n_samples * first.n_channels <= layout_for(model, {}, first.n_channels).size:
        return "no more residuals than free parameters"
    for i, t in enumerate(tables):
        if t.sigma is not None:
            return f"table {i} has sigma (the texel engine does not weight by it)"
        if t.weight is not None and not np.all(t.weight == 1.0):
            return f"table {i} has weights (the texel engine does not apply them)"
    return None


class StackedTables(NamedTuple):
    """Equally sized tables as arrays: ``values (T, M, C)``, directions ``(M, 3)`` when every
    table has the same (``shared``), else ``(T, M, 3)``; and the tables themselves."""

    values: np.ndarray
    wi: np.ndarray
    wo: np.ndarray
    shared: bool
    tables: tuple


def stack_tables(tables):
    """:class:`StackedTables` of ``tables`` (numpy only: one stack per field)."""
    values = np.stack([t.values for t in tables])
    wi = np.stack([t.wi for t in tables])
    wo = np.stack([t.wo for t in tables])
    shared = bool(np.array_equal(wi, np.broadcast_to(wi[:1], wi.shape))
                  and np.array_equal(wo, np.broadcast_to(wo[:1], wo.shape)))
    if shared:
        wi, wo = wi[0], wo[0]
    return StackedTables(values, wi, wo, shared, tuple(tables))


# ---------------------------------------------------------------------- linearisation


class TexelBatch(NamedTuple):
    """Solutions of a stack of tables and their linearisation (numpy, leading axis: tables)."""

    values: dict
    """The constrained free parameters, ``(T,)`` or ``(T, C)`` float64 arrays."""
    z: np.ndarray
    """Unconstrained solution (T, P), in the solve's dtype."""
    jtj: np.ndarray
    g: np.ndarray
    rss: np.ndarray
    """Objective per table (mean square of the log residual)."""
    dpdz: np.ndarray
    codes: np.ndarray
    """Solver result code per table: the texel engine's lanes :data:`~._solver.SUCCESS` when
    its own convergence mask is set, else the first of :data:`~._solver.MAX_STEPS_CODES`."""
    steps: np.ndarray
    """Solver steps per table (each lane runs until it converges or reaches its cap)."""
    eps: np.ndarray
    """The log floor (T, C)."""


class LaneSolution(NamedTuple):
    """What :func:`fit_texel_batch` returns."""

    batch: TexelBatch
    """The solutions, linearised."""
    lack_of_fit: object
    """The lane engine's lack-of-fit test of every table
    (:class:`microfit.solve.lackfit_batch.LackOfFit`)."""


def fit_texel_batch(stacked, model, *, dtype, step_tol):
    """Fit every table of ``stacked`` with the solver core's lane engine
    (:func:`microfit.solve.run_lanes`) and linearise the log loss at the solutions
    (:class:`LaneSolution`). A table's solver code is the convergence rule's alone (a
    lack-of-fit failure is the verdict's business, not the solver's)."""
    config = SolverConfig(model, step_tol=float(step_tol), dtype=dtype)
    fit = jax.device_get(run_lanes(stacked.values, stacked.wi, stacked.wo, config=config,
                                   compiled=cache.compiled, lack_of_fit=True))
    codes = np.where(np.asarray(fit.solver_converged, bool), SUCCESS, MAX_STEPS_CODES[0])
    batch = linearise_stacked(stacked, model, fit.params, np.dtype(dtype), codes=codes,
                              steps=np.asarray(fit.steps))
    return LaneSolution(batch, fit.lack_of_fit)


def linearise_stacked(stacked, model, params, dtype, *, codes, steps):
    """The :class:`TexelBatch` of the solutions ``params`` (constrained values of the free
    parameters, ``(T,)`` / ``(T, C)`` arrays) of the tables ``stacked``: clipped into their
    bounds, mapped to the solver's variables ``z`` (as ``dtype``), and the log loss
    linearised there, in one program for all tables."""
    layout = layout_for(model, {}, stacked.values.shape[2])
    cols, values = [], {}
    for name in layout.names:
        v = np.asarray(params[name], np.float64)
        if name != "rotation":
            v = np.clip(v, SPECS[name].lower, SPECS[name].upper)
        values[name] = v
        cols.append(to_unconstrained(name, v, xp=np).reshape(len(v), -1))
    z = np.concatenate(cols, axis=1).astype(dtype)
    # Padded as the general engine pads a batch (rows and table count): the normal equations
    # come from its pool's program (:func:`~._solver.stacked_terms_at`), no program of its own.
    tables = list(stacked.tables)
    padded = tables + [tables[-1]] * (bucket_size(len(tables), MIN_TABLES) - len(tables))
    with jax.enable_x64(dtype == np.float64):
        problem = prepare_stacked(padded, "log", {}, None, None, dtype, pad=True)
        out = stacked_terms_at(z, problem, model=model, layout=layout, loss="log",
                               width=min(len(padded), POOL))
        eps = np.asarray(jax.device_get(problem.eps), np.float64)[: len(tables)]
    jtj, g, rss, dpdz = (np.asarray(x, np.float64) for x in (out.jtj, out.g, out.rss, out.dpdz))
    return TexelBatch(values=values, z=z, jtj=jtj, g=g, rss=rss, dpdz=dpdz,
                      codes=np.asarray(codes), steps=np.asarray(steps), eps=eps)


#: Rows of a stack of NamedTuples (:func:`microfit.solve.verdict.take`).
take_rows = take


def canonical_axes(params):
    """Anisotropic solutions as :meth:`FitResult.build` reports them (in place): where
    ``alpha_x < alpha_y``, the equivalent ``(alpha_y, alpha_x, rotation + pi/2)``."""
    if "rotation" not in params:
        return params
    swap = params["alpha_x"] < params["alpha_y"]
    ax, ay = params["alpha_x"], params["alpha_y"]
    params["alpha_x"], params["alpha_y"] = np.where(swap, ay, ax), np.where(swap, ax, ay)
    params["rotation"] = params["rotation"] + np.where(swap, 0.5 * np.pi, 0.0)
    return params


# ---------------------------------------------------------------------- assessment
class StackedAssessment(NamedTuple):
    """:func:`._assess.assess` of every table at once (leading axis: tables)."""

    converged: np.ndarray
    bound: np.ndarray
    """(T, P) entries held on a bound."""
    cov: np.ndarray
    """(T, P, P) covariance of the constrained free parameters (NaN where not defined)."""
    rank: np.ndarray
    condition: np.ndarray
    dof: np.ndarray
    identified: np.ndarray
    """(T,) the verdict's identifiability (:attr:`microfit.solve.verdict.Verdict.identified`)."""
    max_vif: np.ndarray
    """(T,) the largest variance inflation factor (:func:`microfit.solve.verdict.max_vif`)."""


def assess_stacked(batch, values, layout, step_tol, texel_bound):
    """The verdict of every table (:func:`microfit.solve.judge`, the rule of
    :func:`._assess.assess`) and the covariance by the delta method.

    ``values`` are the tables' data ``(T, M, C)``; ``texel_bound`` (T,) marks solutions on
    the texel engine's alpha bound (never converged). No sigma (the covariance is scaled by
    the residual variance) and the solver's step cap accepted, as in the general engine's
    batches.
    """
    n_res = values.shape[1] * values.shape[2]
    bound = on_bound(layout, batch.z)
    w = floor_weights(values, batch.eps[:, None, :])
    v = judge(batch.z, batch.jtj, batch.g, batch.rss, batch.codes, bound, n_res=n_res,
              n_effective=np.sum(w * w, axis=(1, 2)), absolute=False, step_tol=step_tol,
              allow_max_steps=True)
    return StackedAssessment(converged=v.converged & ~texel_bound, bound=bound,
                             cov=delta_covariance(v.cov_z, batch.dpdz), rank=v.rank,
                             condition=v.condition, dof=v.dof, identified=v.identified,
                             max_vif=max_vif(v))


class _Output(NamedTuple):
    """One table's solution in the fields :func:`._assess.assess` reads."""

    z: np.ndarray
    jtj: np.ndarray
    g: np.ndarray
    rss: float
    code: int
    steps: int


def assess_one(batch, k, table, layout, step_tol):
    """:func:`._assess.assess` of table ``k`` of ``batch`` (its message and covariance),
    and the constrained covariance by the delta method."""
    out = _Output(batch.z[k], batch.jtj[k], batch.g[k], batch.rss[k], int(batch.codes[k]),
                  int(batch.steps[k]))
    check = assess(out, table, layout, step_tol, allow_max_steps=True)
    return check, delta_covariance(check.cov_z, batch.dpdz[k])
