"""Many fits at once: a stack of equally sized tables (materials, texels) fitted together.

A plain ``jax.vmap`` of a solve runs every lane for as many steps as the slowest lane needs.
Here the tables run in a pool of lanes (:mod:`._pool`; for ``"lm"`` :func:`microfit.fit`'s own
loop and rule), and a lane whose table stopped takes the next one. Table counts are padded to
buckets (:data:`~._problem.MIN_TABLES`), so batches of similar sizes share their programs.

That is the general engine (``engine="general"``). Batches the per-texel engine of
:mod:`microfit.maps` serves (the log loss, Schlick Fresnel, no fixed parameters, sigma or
weights; :func:`._texel_batch.unsupported`) run on it instead (``engine="auto"``, the
default): texels in lanes, each until it converges or reaches its step cap by the same rule,
every table assessed as the general engine assesses it, and the tables it leaves unconverged
solved again by the general engine.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..params import SPECS
from .. import cache
from ..solve import StackedFit, delta_covariance, wrap_rotation
from ..solve.stacked import FIELDS as STACKED_FIELDS
from ..solve.verdict import floor_weights, max_vif
from ..solve.lackfit import FAIL, WARNING, lack_of_fit, lack_text
from ..solve.lackfit_batch import lack_of_fit_batch
from ._assess import FROM_ROWS, assess, batch_row_terms, stacked_verdict, verdict_diagnostics
from ._init import grid_problem_stacked, grid_starts_stacked, stack_candidates
from ._layout import as_fixed, layout_for
from ._pool import pool_lm, pool_optx
from ._problem import MIN_TABLES, bucket_size, prepare_stacked
from ._solver import POOL, Limits, stacked_terms_at
from ._solver.lm import ATOL, DAMPING, RTOL
from ._texel_batch import (COMPILE_SECONDS, ENGINES, TEXEL_ALPHA_MIN, assess_one,
                           assess_stacked, canonical_axes, fit_texel_batch,
                           linearise_stacked, stack_tables, take_rows, unsupported)
from ._derived import add_derived
from .diagnostics import FitDiagnostics
from .losses import LOSSES
from .result import FitResult

__all__ = ["fit_batch", "BatchFitResult"]

#: The smallest batch the general engine re-solves for the texel engine (fewer unconverged
#: tables are padded to it: one compiled shape for every count up to it).
MIN_REFIT = 8

@dataclass
class BatchFitResult:
    """Results of :func:`fit_batch`, as arrays with a leading batch axis.

    ``fit`` is the one record of many fits (:class:`~microfit.solve.StackedFit`, what
    :func:`microfit.fit_texels` returns), its fields also read as attributes: ``params`` /
    ``stderr`` map parameter names to arrays of shape ``(B,)`` or ``(B, C)``; ``converged``,
    ``steps``, ``objective`` (``r^T r`` at the solution), ``dof`` (effective residual degrees
    of freedom), ``identifiable`` and ``max_vif`` are ``(B,)``. ``results()`` gives one
    :class:`FitResult` each (built on first call when the texel engine ran).
    ``diagnostics["engine"]`` names the engine that ran (``"texels"`` or ``"general"``),
    ``diagnostics["engine_reason"]`` why ``engine="auto"`` did not pick the texel engine
    (``None`` when it did or was not asked).
    """

    model: object
    fit: StackedFit
    diagnostics: dict = field(default_factory=dict)
    _items: list = field(default_factory=list, repr=False)
    _build: object = field(default=None, repr=False)

    def __getattr__(self, name):
        if name in STACKED_FIELDS and "fit" in self.__dict__:
            return getattr(self.__dict__["fit"], name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def results(self):
        if self._build is not None:
            self._items, self._build = self._build(), None
        return list(self._items)

    def __len__(self):
        return len(self.fit.converged)


def fit_batch(tables, model, loss="log", fix=None, *, solver="lm", dtype="float64", rtol=RTOL,
              atol=ATOL, max_steps=256, chunk_steps=8, pool=POOL, step_tol=0.01,
              log_floor=None, engine="auto"):
    """Fit ``model`` to each of ``tables`` (equal sizes and channels), all at once.

    Parameters are as for :func:`microfit.fit` (no coarse-to-fine stage and one grid start
    per table: batches are meant for many small tables).

    ``engine="texels"`` fits the batch with the per-texel engine of :mod:`microfit.maps`
    (tables in vmapped lanes, Levenberg-Marquardt by the rule of every solve,
    :mod:`microfit.solve.lm`, each lane until it converges or reaches its step cap, the normal
    equations solved through their structure; :mod:`._texel_batch`), and assesses every
    table as the general engine does (covariance, convergence rule). It serves the log loss
    with the default floor, Schlick Fresnel, no fixed parameters, no sigma or weights,
    no multiple-scattering lobe and ``solver="lm"``; ``rtol``, ``atol``, ``max_steps``,
    ``chunk_steps`` and ``pool`` do not apply to it. ``engine="general"`` runs microfit's
    solvers on a pool of ``pool`` lanes (a finished lane takes the next table; an
    optimistix solver ``chunk_steps`` steps at a time). ``engine="auto"`` (the default)
    takes the texel engine when it serves the batch, else the general one, and says why in
    ``diagnostics["engine_reason"]``; on the texel engine, the tables it leaves unconverged
    are fitted again by the general engine (``diagnostics["refitted"]`` counts them; each
    result's ``diagnostics.engine`` names its engine). Returns a :class:`BatchFitResult`.
    """
    tables = list(tables)
    if not tables:
        raise ValueError("fit_batch needs at least one table")
    shapes = {(t.n_samples, t.n_channels) for t in tables}
    if len(shapes) != 1:
        raise ValueError(f"fit_batch needs tables of equal size and channels, got {sorted(shapes)}")
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}; valid: {', '.join(map(repr, LOSSES))}")
    if loss == "robust":
        raise ValueError("loss='robust' is not available in fit_batch (use microfit.fit)")
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; valid: {', '.join(map(repr, ENGINES))}")
    dtype = np.dtype(dtype).name
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    reason = None if engine == "general" else unsupported(tables, model, loss, fix, solver,
                                                           log_floor)
    if engine == "texels" and reason is not None:
        raise ValueError(f"engine='texels' cannot fit this batch: {reason}")
    if engine != "general" and reason is None:
        general = dict(solver=solver, rtol=rtol, atol=atol, max_steps=max_steps,
                       chunk_steps=chunk_steps, pool=pool)
        return _fit_texels(tables, model, dtype=dtype, step_tol=step_tol,
                           refit=general if engine == "auto" else None)
    result = _fit_general(tables, model, loss, fix, solver=solver, dtype=dtype, rtol=rtol,
                          atol=atol, max_steps=max_steps, chunk_steps=chunk_steps, pool=pool,
                          step_tol=step_tol, log_floor=log_floor)
    result.diagnostics.update(engine="general", engine_reason=reason)
    return result


class GeneralSolve(NamedTuple):
    """The general engine's solver outputs: one :class:`~._solver.SolveOutput` per table
    (numpy), the steps each took, the pool's program calls, and every table's residuals at its
    solution with its log floor (for the lack-of-fit test)."""

    final: list
    steps: np.ndarray
    chunks: int
    residuals: np.ndarray
    """``(T, N, C)`` in the loss's units (row padding cut)."""
    eps: np.ndarray
    """``(T, C)`` the log floor of each table."""


def _fit_general(tables, model, loss, fix, *, solver, dtype, rtol, atol, max_steps,
                 chunk_steps, pool, step_tol, log_floor):
    """The general engine of :func:`fit_batch` (microfit's solvers on a pool of lanes)."""
    t_start = time.perf_counter()
    compile_before = cache.COMPILE_STATS["seconds"]
    fixed = as_fixed(model, fix, tables[0].n_channels)
    layout = layout_for(model, fixed, tables[0].n_channels)
    n_tables = len(tables)
    solved = _solve_general(tables, model, loss, fixed, layout, solver=solver, dtype=dtype,
                            rtol=rtol, atol=atol, max_steps=max_steps, chunk_steps=chunk_steps,
                            pool=pool, step_tol=step_tol, log_floor=log_floor)
    final, steps, chunks = solved.final, solved.steps, solved.chunks
    compile_s = cache.COMPILE_STATS["seconds"] - compile_before

    items = []
    rows = [batch_row_terms(solved.residuals[lane], table, loss, solved.eps[lane])
            for lane, table in enumerate(tables)]
    verdicts = stacked_verdict(final, tables, layout, step_tol, rows)  # one call for all
    lack = _lack_of_fit_rows(tables, rows)  # (without sigma: every table's test at once)
    for lane, table in enumerate(tables):
        check = assess(final[lane], table, layout, step_tol, allow_max_steps=True,
                       rows=rows[lane], verdict=take_rows(verdicts, lane),
                       lack=FROM_ROWS if lack is None else lack.record(lane))
        cov = delta_covariance(check.cov_z, final[lane].dpdz)
        diag = FitDiagnostics(solver=solver, loss=loss, dtype=dtype, n_free=layout.size,
                              converged=check.converged, message=check.message,
                              solver_result=int(check.code), steps=int(steps[lane]),
                              objective=float(check.rss), residual_rms=float(np.sqrt(check.rss)),
                              n_samples=table.n_samples, n_channels=table.n_channels,
                              at_bound=check.at_bound, batch=True, engine="general",
                              **check.diagnostics)
        items.append(FitResult.build(model, layout, check.z, cov, fixed, table, diag,
                                     values=final[lane].values))
    names = items[0].params.keys()
    params = {n: np.stack([np.asarray(r.params[n]) for r in items]) for n in names}
    stderr = {n: np.stack([np.asarray(r.stderr[n]) for r in items]) for n in names}
    return BatchFitResult(
        model=model,
        fit=StackedFit(params=params, stderr=stderr,
                       objective=np.array([float(f.rss) for f in final]),
                       dof=np.asarray(verdicts.dof, np.float64),
                       converged=np.array([r.converged for r in items]),
                       identifiable=np.asarray(verdicts.identified, bool),
                       max_vif=max_vif(verdicts), steps=steps),
        diagnostics=dict(wall_time_s=time.perf_counter() - t_start, compile_time_s=compile_s,
                         chunks=chunks, n_tables=n_tables),
        _items=items,
    )


def _lack_of_fit_rows(tables, rows):
    """The lack-of-fit test of every table without sigma from its :class:`RowTerms`, batched
    (:func:`~microfit.solve.lackfit_batch.lack_of_fit_batch`: the rules of the one test,
    tables of one geometry paired once); ``None`` with sigma (each table's chi-square)."""
    if tables[0].sigma is not None:
        return None
    wi, wo = np.stack([r.wi for r in rows]), np.stack([r.wo for r in rows])
    if np.array_equal(wi, np.broadcast_to(wi[:1], wi.shape)) and \
            np.array_equal(wo, np.broadcast_to(wo[:1], wo.shape)):
        wi, wo = wi[0], wo[0]  # one geometry: paired once
    return lack_of_fit_batch(np.stack([r.residuals for r in rows]),
                             np.stack([r.weights for r in rows]), wi, wo,
                             np.stack([r.values for r in rows]))


def _solve_general(tables, model, loss, fixed, layout, *, solver, dtype, rtol, atol,
                   max_steps, chunk_steps, pool, step_tol, log_floor):
    """Solve every table on the general engine's pool of lanes (:class:`GeneralSolve`)."""
    x64 = dtype == "float64"
    jdtype = jnp.float64 if x64 else jnp.float32
    n_tables = len(tables)
    # The stack padded with copies of the last table to a bucket of table counts, so that
    # batches of similar sizes run the same programs; the copies are never solved.
    padded = list(tables) + [tables[-1]] * (bucket_size(n_tables, MIN_TABLES) - n_tables)
    with jax.enable_x64(x64):
        problem = prepare_stacked(padded, loss, fixed, log_floor, None, jdtype, pad=True)
        # The grid start of every table from the same subsample of rows (as in `fit`).
        grid = grid_problem_stacked(padded, loss, fixed, log_floor, jdtype, problem=problem)
        rough = stack_candidates(model, fixed, jdtype)
        zs, objs = cache.call(grid_starts_stacked, dict(model=model, layout=layout,
                                                           loss=loss), rough, grid)
        best = np.argmin(np.nan_to_num(np.asarray(objs), nan=np.inf), axis=1)[:n_tables]
        z = np.asarray(zs)[np.arange(n_tables), best]

        # A pool of `width` lanes: a lane that finishes is refilled with the next table, so
        # one slow fit never holds the others back and the program has one shape.
        width = min(len(padded), pool)
        limits = Limits(np.asarray(rtol, jdtype), np.asarray(atol, jdtype),
                        np.asarray(max_steps if solver == "lm" else chunk_steps, np.int32),
                        np.asarray(DAMPING, jdtype))
        terms = dict(model=model, layout=layout, loss=loss)
        if solver == "lm":
            final, steps, chunks = pool_lm(limits, z, problem, terms, width, n_tables,
                                           absolute=tables[0].sigma is not None,
                                           step_tol=float(step_tol))
        else:
            static = dict(terms, solver=solver, max_steps=None,
                          absolute=tables[0].sigma is not None, step_tol=float(step_tol),
                          bounded=layout.bounded)
            final, steps, chunks = pool_optx(limits, z, problem, static, width, n_tables,
                                             max_steps)
        # The residuals at the solutions (the lack-of-fit test), in the pool's own shapes.
        z_all = np.stack([np.asarray(final[min(k, n_tables - 1)].z)
                          for k in range(len(padded))]).astype(jdtype)
        at = stacked_terms_at(z_all, problem, width=width, **terms)
        residuals = at.residuals
        for k in range(n_tables):
            if final[k].values is None:
                final[k] = final[k]._replace(
                    values=jax.tree_util.tree_map(lambda v, k=k: v[k], at.values),
                    dpdz=at.dpdz[k])
        eps = jax.device_get(problem.eps)
    n = tables[0].n_samples
    eps = np.broadcast_to(np.asarray(eps), (len(padded), tables[0].n_channels))[:n_tables]
    return GeneralSolve(final, steps, chunks, np.asarray(residuals)[:n_tables, :n], eps)


def _fit_texels(tables, model, *, dtype, step_tol, refit):
    """:func:`fit_batch` on the texel engine (:mod:`._texel_batch`); with ``refit`` (the
    general engine's settings), the tables it leaves unconverged are solved again by the
    general engine, and every table is assessed the same way."""
    t_start = time.perf_counter()
    compile_before = COMPILE_SECONDS.total()
    n_ch = tables[0].n_channels
    layout = layout_for(model, {}, n_ch)
    stacked = stack_tables(tables)
    batch, lane_lack = fit_texel_batch(stacked, model, dtype=dtype, step_tol=step_tol)
    alphas = np.stack([batch.values[n] for n in layout.names if n.startswith("alpha")], axis=1)
    on_bound = np.any(alphas <= TEXEL_ALPHA_MIN * (1.0 + 1e-6), axis=1)
    check = assess_stacked(batch, stacked.values, layout, step_tol, on_bound)
    engines = np.full(len(tables), "texels", dtype=object)
    fails = np.flatnonzero(~check.converged)
    if refit is not None and fails.size:
        batch = _refit_general(tables, model, batch, fails, dtype=dtype, step_tol=step_tol,
                               options=refit)
        engines[fails] = "general"
        on_bound[fails] = False
        again = assess_stacked(take_rows(batch, fails), stacked.values[fails], layout,
                               step_tol, on_bound[fails])
        check = type(check)(**{name: _put_rows(full, fails, part) for (name, full), part
                               in zip(check._asdict().items(), again)})
    converged = check.converged.copy()
    messages = np.full(len(tables), "converged", dtype=object)
    covs = check.cov
    # Tables that fail the rule: the general engine's own assessment, for its message.
    for k in np.flatnonzero(~converged):
        one, cov = assess_one(batch, k, tables[k], layout, step_tol)
        covs[k] = cov
        messages[k] = one.message
        if on_bound[k]:
            messages[k] = (f"alpha on the texel engine's lower bound {TEXEL_ALPHA_MIN:g} "
                           "(engine='general' fits below it)")
        converged[k] = one.converged and not on_bound[k]
    # The lack-of-fit test of every table, as the general engine runs it (one verdict): the
    # lane engine's for its solutions, the scalar test for the general engine's refits.
    verdicts = _texel_verdicts(tables, model, layout, batch, check, dtype, lane_lack,
                               fails if refit is not None else np.zeros(0, int))
    for k, v in enumerate(verdicts):
        if converged[k] and v.lack_of_fit is not None and v.lack_of_fit["flag"] == FAIL:
            converged[k] = False
            messages[k] = "lack of fit: " + lack_text(v.lack_of_fit)
    sd = np.sqrt(np.clip(np.diagonal(covs, axis1=1, axis2=2), 0, None))
    params, stderr = {}, {}
    start = 0
    for name, size in zip(layout.names, layout.sizes):
        params[name] = batch.values[name]
        err = sd[:, start:start + size]
        stderr[name] = err if SPECS[name].colour else err[:, 0]
        start += size
    if "rotation" in params:  # into (-pi/2, pi/2], as FitResult.build reports it
        params["rotation"] = wrap_rotation(params["rotation"])
    add_derived(model, params, stderr)
    labels = layout.labels

    def build():
        items = []
        for k, table in enumerate(tables):
            diag = FitDiagnostics(solver="lm", loss="log", dtype=dtype, n_free=layout.size,
                                  converged=bool(converged[k]), message=messages[k],
                                  solver_result=int(batch.codes[k]), steps=int(batch.steps[k]),
                                  objective=float(batch.rss[k]),
                                  residual_rms=float(np.sqrt(batch.rss[k])),
                                  n_samples=table.n_samples, n_channels=table.n_channels,
                                  at_bound=[lab for lab, b in zip(labels, check.bound[k]) if b],
                                  batch=True, engine=engines[k], **verdicts[k].diagnostics)
            items.append(FitResult(
                model=model,
                params={n: v[k].copy() if v.ndim > 1 else float(v[k]) for n, v in params.items()},
                stderr={n: v[k].copy() if v.ndim > 1 else float(v[k]) for n, v in stderr.items()},
                covariance=covs[k], covariance_names=labels, fixed=(), diagnostics=diag,
                data={"path": table.path, "sha256": table.sha256,
                      "n_samples": table.n_samples, "channels": list(table.channels)}))
        return items

    return BatchFitResult(
        model=model,
        fit=StackedFit(params=params, stderr=stderr,
                       objective=np.asarray(batch.rss, np.float64).copy(),
                       dof=np.asarray(check.dof, np.float64), converged=converged,
                       identifiable=np.asarray(check.identified, bool),
                       max_vif=np.asarray(check.max_vif, np.float64), steps=batch.steps.copy()),
        diagnostics=dict(wall_time_s=time.perf_counter() - t_start,
                         compile_time_s=COMPILE_SECONDS.total() - compile_before,
                         n_tables=len(tables), engine="texels", engine_reason=None,
                         refitted=int(fails.size) if refit is not None else 0),
        _build=build,
    )


def _texel_verdicts(tables, model, layout, batch, check, dtype, lack, refitted):
    """Per table, the :class:`~._assess.Assessment` parts the texel engine's stacked verdict
    lacks: the lack-of-fit test, identifiability and warnings.

    ``lack`` is the lane engine's test of its solutions
    (:class:`~microfit.solve.lackfit_batch.LackOfFit`: the rules of
    :func:`~microfit.solve.lackfit.lack_of_fit`, batched); the tables ``refitted`` by the
    general engine are tested on their residuals at its solutions (one vmapped program,
    padded as the refit is)."""
    records = [lack.record(k) for k in range(len(tables))]
    if refitted.size:
        size = max(MIN_REFIT, 1 << int(refitted.size - 1).bit_length())
        picks = np.concatenate([refitted, np.full(size - refitted.size, refitted[0])])
        x64 = dtype == "float64"
        with jax.enable_x64(x64):
            problem = prepare_stacked([tables[k] for k in picks], "log", {}, None, None,
                                      jnp.float64 if x64 else jnp.float32, pad=True)
            residuals = stacked_terms_at(np.asarray(batch.z[picks]), problem, model=model,
                                         layout=layout, loss="log",
                                         width=min(size, POOL)).residuals
            eps = jax.device_get(problem.eps)
        for n, k in enumerate(refitted):
            rows = batch_row_terms(residuals[n], tables[k], "log", eps[n])
            records[k] = lack_of_fit(float(batch.rss[k]), tables[k].n_samples
                                     * tables[k].n_channels, float(check.dof[k]), False, rows)
    out = []
    for k, table in enumerate(tables):
        w = floor_weights(np.asarray(table.values, np.float64), batch.eps[k])
        out.append(TexelVerdict(records[k], int(check.rank[k]), float(check.condition[k]),
                                float(check.dof[k]), table.n_samples * table.n_channels,
                                float(np.sum(w * w)), layout.size))
    return out


class TexelVerdict(NamedTuple):
    """One table's lack-of-fit test and identifiability on the texel engine."""

    lack_of_fit: dict | None
    rank: int
    condition: float
    dof: float
    n_residuals: int
    n_effective: float
    n_free: int

    @property
    def diagnostics(self):
        """The fields :attr:`~._assess.Assessment.diagnostics` gives the general engine's."""
        notes = []
        if self.lack_of_fit is not None and self.lack_of_fit["flag"] == WARNING:
            notes.append("lack of fit: " + lack_text(self.lack_of_fit))
        undetermined = [] if self.rank >= self.n_free else ["(not named by the texel engine)"]
        return verdict_diagnostics(self.n_residuals, self.n_effective, self.n_free, self.dof,
                                   self.rank, self.condition, undetermined, self.lack_of_fit,
                                   notes)


def _refit_general(tables, model, batch, rows, *, dtype, step_tol, options):
    """``batch`` with the solutions of ``tables[rows]`` replaced by the general engine's,
    linearised as the others (padded to a power of two, at least :data:`MIN_REFIT`, with
    repeats of the first row, so that few shapes are ever compiled)."""
    size = max(MIN_REFIT, 1 << int(rows.size - 1).bit_length())
    picks = np.concatenate([rows, np.full(size - rows.size, rows[0])])
    sub_tables = [tables[k] for k in picks]
    layout = layout_for(model, {}, tables[0].n_channels)
    solved = _solve_general(sub_tables, model, "log", {}, layout, dtype=dtype,
                            step_tol=step_tol, log_floor=None, **options)
    values = {name: np.stack([np.asarray(f.values[name], np.float64) for f in solved.final])
              for name in layout.names}
    sub = linearise_stacked(stack_tables(sub_tables), model, canonical_axes(values),
                            np.dtype(dtype), codes=[int(f.code) for f in solved.final],
                            steps=solved.steps)
    return type(batch)(**{name: _put_rows(full, rows, part) for (name, full), part
                          in zip(batch._asdict().items(), take_rows(sub, np.arange(rows.size)))})


def _put_rows(full, rows, part):
    """A copy of ``full`` (an array or a dict of arrays) with ``full[rows] = part``."""
    if isinstance(full, dict):
        return {k: _put_rows(v, rows, part[k]) for k, v in full.items()}
    out = full.copy()
    out[rows] = part
    return out
