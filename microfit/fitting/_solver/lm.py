"""microfit's Levenberg-Marquardt on the normal equations: one pass over the data per step.

References
----------
K. Levenberg (1944), D. Marquardt (1963); K. Madsen, H. B. Nielsen, O. Tingleff, "Methods
for Non-Linear Least Squares Problems", 2nd ed., DTU 2004 (algorithm 3.16).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .._residual import normal_terms
from . import MAX_STEPS_CODES, NONFINITE, SolveOutput
from .check import equilibrated_inv, gauss_newton_check

__all__ = ["solve", "LM_UNROLL", "DAMPING_FLOOR"]

#: Steps unrolled before the while loop (see :func:`solve`).
LM_UNROLL = 2

#: Floor of Marquardt's diagonal scaling, relative to the largest diagonal entry of
#: ``J^T J``: near a bound the transform's derivative vanishes, and without a floor that
#: entry is undamped (the measurement behind the value: benchmarks/results/fit_solver_notes.md).
DAMPING_FLOOR = 1e-2


def solve(rtol, atol, z0, problem, *, model, layout, loss, max_steps, step_tol, absolute,
          damping=1e-3):
    """Levenberg-Marquardt from ``z0``; returns a :class:`~microfit.fitting._solver.SolveOutput`.

    Each step solves ``(J^T J + mu diag(J^T J)) h = -J^T r`` (Marquardt's scaling, so the
    damping is invariant to the units of the parameters) and evaluates
    :func:`~microfit.fitting._residual.normal_terms` at the trial point, which are reused as
    the next linearisation when the step is accepted. ``mu`` follows Nielsen's gain-ratio
    update (Madsen, Nielsen & Tingleff 2004, algorithm 3.16). Stops when the remaining
    Gauss-Newton step is below ``step_tol`` standard errors
    (:func:`~.check.gauss_newton_check`), when the relative reduction of ``r^T r`` and the
    step are below ``rtol``, when the gradient is below ``atol``, or at ``max_steps``.
    """
    terms = partial(normal_terms, model, layout, loss)
    n_res = sum(int(np.prod(yc.shape)) for yc in problem.y)
    check = partial(gauss_newton_check, n_res=n_res, absolute=absolute, step_tol=step_tol,
                    bounded=layout.bounded)
    dtype = z0.dtype
    p = z0.shape[0]
    jtj0, g0, rss0 = terms(z0, problem)
    ok0, _ = check(z0, jtj0, g0, rss0)
    tiny = jnp.asarray(jnp.finfo(dtype).tiny, dtype)

    def cond(state):
        return (state["k"] < max_steps) & ~state["done"]

    def body(state):
        z, jtj, g, rss, mu, nu = (state[k] for k in ("z", "jtj", "g", "rss", "mu", "nu"))
        diag = jnp.diagonal(jtj)
        scale = jnp.maximum(diag, DAMPING_FLOOR * jnp.max(diag) + tiny)
        h = -equilibrated_inv(jtj + mu * jnp.diag(scale)) @ g
        z_new = z + h
        jtj_n, g_n, rss_n = terms(z_new, problem)
        predicted = -(2.0 * (h @ g) + h @ (jtj @ h))
        actual = rss - rss_n
        gain = actual / jnp.maximum(predicted, tiny)
        accept = jnp.isfinite(rss_n) & (gain > 0)
        mu_acc = mu * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
        pick = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
        z, jtj, g, rss = pick(z_new, z), pick(jtj_n, jtj), pick(g_n, g), pick(rss_n, rss)
        ok, _ = check(z, jtj, g, rss)
        small = (jnp.abs(actual) <= rtol * rss) & (predicted <= rtol * rss) & (
            jnp.max(jnp.abs(h)) <= rtol * (1.0 + jnp.max(jnp.abs(z))))
        stalled = jnp.max(jnp.abs(h)) <= 1e-15 * (1.0 + jnp.max(jnp.abs(z)))
        done = (accept & (ok | small)) | (jnp.max(jnp.abs(g)) <= atol) | stalled
        return dict(z=z, jtj=jtj, g=g, rss=rss, mu=jnp.where(accept, mu_acc, mu * nu),
                    nu=jnp.where(accept, 2.0, 2.0 * nu).astype(dtype), k=state["k"] + 1,
                    done=done)

    state = dict(z=z0, jtj=jtj0, g=g0, rss=rss0, mu=jnp.asarray(damping, dtype),
                 nu=jnp.asarray(2.0, dtype), k=jnp.asarray(0),
                 done=ok0 | (jnp.max(jnp.abs(g0)) <= atol) | (p == 0))
    # The first steps unrolled (each skipped once done): a pass over the data runs faster
    # outside a while loop on XLA:CPU (benchmarks/results/fit_solver_notes.md).
    for _ in range(min(LM_UNROLL, max_steps)):
        state = jax.lax.cond(cond(state), body, lambda st: st, state)
    state = jax.lax.while_loop(cond, body, state)
    code = jnp.where(state["done"], 0, MAX_STEPS_CODES[1])
    code = jnp.where(jnp.isfinite(state["rss"]), code, NONFINITE)
    return SolveOutput(state["z"], code, state["k"], state["jtj"], state["g"], state["rss"])
