"""The general engine's pool of lanes (:func:`microfit.fit_batch`): a lane whose table stopped
takes the next table, so one slow fit never holds the others back and every program sees one
shape.

``"lm"`` (:func:`pool_lm`) is :func:`microfit.fit`'s own loop and rule on the host
(:func:`~._solver.lm.solve_pool`), one program for every lane's normal equations per pass
(:data:`~._solver.stacked_terms`); an optimistix solver (:func:`pool_optx`) runs
``chunk_steps`` steps a call of its vmapped solve (:data:`pool_step`), a lane leaving once it
converged by the solver's criterion or the statistical check.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .. import cache
from ._problem import BATCH_AXES, gather_lanes
from ._solver import MAX_STEPS_CODES, SOLVE_STATIC, SUCCESS, SolveOutput, solve_impl, stacked_terms
from ._solver.check import gauss_newton_check
from ._solver.lm import solve_pool

__all__ = ["pool_lm", "pool_optx", "pool_step"]


def _converged(out, n_res, absolute, step_tol, bounded):
    """The statistical convergence check of :func:`._assess.assess`, in JAX, for one lane."""
    ok, _ = gauss_newton_check(out.z, out.jtj, out.g, out.rss, n_res=n_res, absolute=absolute,
                               step_tol=step_tol, bounded=bounded)
    solver_ok = (out.code == SUCCESS) | jnp.isin(out.code, jnp.asarray(MAX_STEPS_CODES))
    return ok & solver_ok


def _pool_step_impl(limits, z, lanes, problem, *, absolute, step_tol, bounded, **static):
    """One chunk of solver steps for the lanes of the pool (gathered inside the program)."""
    sub = gather_lanes(problem, lanes)
    fn = partial(solve_impl, step_tol=step_tol, absolute=absolute, **static)
    out = jax.vmap(fn, in_axes=(None, 0, BATCH_AXES))(limits, z, sub)
    conv = jax.vmap(partial(_converged, n_res=problem.n_res, absolute=absolute, step_tol=step_tol,
                            bounded=bounded))(out)
    return out, conv


#: :func:`_pool_step_impl`, jitted (call it through :func:`._compile.call`).
pool_step = jax.jit(
    _pool_step_impl,
    static_argnames=SOLVE_STATIC + ("bounded",),
)


def pool_lm(limits, z, problem, terms, width, n_tables, *, absolute, step_tol):
    """``"lm"`` on the pool: :func:`~._solver.lm.solve_pool`, the normal equations of the
    pool's lanes from one program (:data:`~._solver.stacked_terms`) per pass."""
    passes = [0]

    def normal(zs, lanes):
        passes[0] += 1
        out = cache.call(stacked_terms, terms, np.asarray(zs, z.dtype), lanes, problem)
        return jax.device_get(out[:3])

    out = solve_pool(limits, z, normal, width=width, n_res=problem.n_res,
                     bounded=terms["layout"].bounded, absolute=absolute, step_tol=step_tol)
    final = [SolveOutput(*(None if x is None else x[k] for x in out)) for k in range(n_tables)]
    return final, np.asarray(out.steps, int), passes[0]


def pool_optx(limits, z, problem, static, width, n_tables, max_steps):
    """An optimistix solver on the pool: ``limits.max_steps`` steps per call of one program
    (:data:`pool_step`), a lane leaving when it converged, failed or reached ``max_steps``."""
    jdtype = z.dtype
    final = [None] * n_tables
    steps = np.zeros(n_tables, dtype=int)
    slots = np.arange(width)
    queue = list(range(width, n_tables))
    active = slots < n_tables  # (a lane beyond the tables runs a copy of an active one)
    z_slots = z[np.minimum(slots, n_tables - 1)].copy()
    chunks = 0
    while active.any():
        lanes = np.where(active, slots, slots[np.argmax(active)])
        out, conv = cache.call(pool_step, static, limits, np.asarray(z_slots, jdtype),
                               lanes, problem)
        out = jax.tree_util.tree_map(np.asarray, out)
        conv = np.asarray(conv)
        chunks += 1
        for k in np.flatnonzero(active):
            lane = slots[k]
            steps[lane] += int(out.steps[k])
            code = int(out.code[k])
            done = (conv[k] or code == SUCCESS or steps[lane] >= max_steps
                    or code not in MAX_STEPS_CODES)
            if not done:
                z_slots[k] = out.z[k]
                continue
            final[lane] = jax.tree_util.tree_map(lambda o, k=k: o[k], out)
            if queue:
                slots[k] = queue.pop(0)
                z_slots[k] = z[slots[k]]
            else:
                active[k] = False
    return final, steps, chunks
