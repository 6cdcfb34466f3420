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

from .._residual import normal_terms
from . import MAX_STEPS_CODES, NONFINITE, SolveOutput
from .check import equilibrated_inv, gauss_newton_check

__all__ = ["solve", "DAMPING", "DAMPING_FLOOR"]

#: Initial damping ``mu`` of a solve from a start that is not known to be close.
DAMPING = 1e-3

#: Floor of Marquardt's diagonal scaling, relative to the largest diagonal entry of
#: ``J^T J``: near a bound the transform's derivative vanishes, and without a floor that
#: entry is undamped (the measurement behind the value: benchmarks/results/fit_solver_notes.md).
DAMPING_FLOOR = 1e-2


def solve(limits, z0, problem, *, model, layout, loss, step_tol, absolute):
    """Levenberg-Marquardt from ``z0``; returns a :class:`~microfit.fitting._solver.SolveOutput`.

    ``limits`` (:class:`~microfit.fitting._solver.Limits`) are arrays: the tolerances, the
    step cap and the initial damping change nothing that is compiled.

    Each step solves ``(J^T J + mu diag(J^T J)) h = -J^T r`` (Marquardt's scaling, so the
    damping is invariant to the units of the parameters) and evaluates
    :func:`~microfit.fitting._residual.normal_terms` at the trial point, which are reused as
    the next linearisation when the step is accepted. ``mu`` follows Nielsen's gain-ratio
    update (Madsen, Nielsen & Tingleff 2004, algorithm 3.16). Stops when the remaining
    Gauss-Newton step is below ``step_tol`` standard errors
    (:func:`~.check.gauss_newton_check`), when the relative reduction of ``r^T r`` and the
    step are below ``rtol``, when the gradient is below ``atol``, or at ``max_steps``.
    """
    rtol, atol, max_steps = limits.rtol, limits.atol, limits.max_steps
    terms = partial(normal_terms, model, layout, loss)
    check = partial(gauss_newton_check, n_res=problem.n_res, absolute=absolute, step_tol=step_tol,
                    bounded=layout.bounded)
    dtype = z0.dtype
    p = z0.shape[0]
    tiny = jnp.asarray(jnp.finfo(dtype).tiny, dtype)

    # The linearisation is traced once, in the loop's body: its first pass (k = 0) only
    # evaluates the terms at z0 (a zero step, always accepted), the later ones at the trial
    # point. Tracing it a second time before the loop doubled the program (and its compile
    # time) for one evaluation; the iterates are the same.
    def cond(state):
        return (state["k"] <= max_steps) & ~state["done"]

    def body(state):
        z, jtj, g, rss, mu, nu = (state[k] for k in ("z", "jtj", "g", "rss", "mu", "nu"))
        first = state["k"] == 0
        diag = jnp.diagonal(jtj)
        scale = jnp.maximum(diag, DAMPING_FLOOR * jnp.max(diag) + tiny)
        h = jnp.where(first, 0.0, -equilibrated_inv(jtj + mu * jnp.diag(scale)) @ g)
        z_new = z + h
        jtj_n, g_n, rss_n = terms(z_new, problem)
        predicted = -(2.0 * (h @ g) + h @ (jtj @ h))
        actual = rss - rss_n
        gain = actual / jnp.maximum(predicted, tiny)
        accept = first | (jnp.isfinite(rss_n) & (gain > 0))
        mu_acc = jnp.where(first, mu, mu * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3))
        pick = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
        z, jtj, g, rss = pick(z_new, z), pick(jtj_n, jtj), pick(g_n, g), pick(rss_n, rss)
        ok, _ = check(z, jtj, g, rss)
        small = (jnp.abs(actual) <= rtol * rss) & (predicted <= rtol * rss) & (
            jnp.max(jnp.abs(h)) <= rtol * (1.0 + jnp.max(jnp.abs(z))))
        stalled = jnp.max(jnp.abs(h)) <= 1e-15 * (1.0 + jnp.max(jnp.abs(z)))
        gradient_small = jnp.max(jnp.abs(g), initial=0.0) <= atol
        done = jnp.where(first, ok | gradient_small | (p == 0),
                         (accept & (ok | small)) | gradient_small | stalled)
        return dict(z=z, jtj=jtj, g=g, rss=rss, mu=jnp.where(accept, mu_acc, mu * nu),
                    nu=jnp.where(accept, 2.0, 2.0 * nu).astype(dtype), k=state["k"] + 1,
                    done=done)

    state = dict(z=z0, jtj=jnp.eye(p, dtype=dtype), g=jnp.zeros(p, dtype),
                 rss=jnp.asarray(jnp.inf, dtype), mu=jnp.asarray(limits.damping, dtype),
                 nu=jnp.asarray(2.0, dtype), k=jnp.asarray(0), done=jnp.asarray(False))
    # One while loop, its body traced once: unrolling the first steps (as before 2026-12-16)
    # cost more compile time than it saved (benchmarks/results/fit_solver_notes.md).
    state = jax.lax.while_loop(cond, body, state)
    state["k"] = state["k"] - 1
    code = jnp.where(state["done"], 0, MAX_STEPS_CODES[1])
    code = jnp.where(jnp.isfinite(state["rss"]), code, NONFINITE)
    return SolveOutput(state["z"], code, state["k"], state["jtj"], state["g"], state["rss"])
