"""microfit's Levenberg-Marquardt on the normal equations: one pass over the data per step.

The dense half of the one rule (:mod:`microfit.solve.lm`: the damping, the gain ratio, the
stopping rules, shared with the lane engine of :mod:`microfit.solve.lanes`):
:class:`LMState`, :func:`trial_step`, :func:`advance`, written once over any leading lane
axis, ``xp`` ``numpy`` or ``jax.numpy``; one loop: :func:`solve_pool` runs it on
the host for a pool of independent problems, each pass one call of the caller's program for
every lane's normal equations, a lane refilled with the next problem when its own stops.
:func:`microfit.fit` is one lane (:func:`solve_host`, the normal equations summed over a
table's row chunks: one compiled chunk program serves every row count),
:func:`microfit.fit_batch` a pool of tables (one program for the pool's lanes). :func:`solve`
runs the same rule inside one program (a ``while_loop``): kept as the rule's reference in
``jax.numpy`` (the tests hold the two loops to the same steps), no entry point uses it.

References
----------
K. Levenberg (1944), D. Marquardt (1963); K. Madsen, H. B. Nielsen, O. Tingleff, "Methods
for Non-Linear Least Squares Problems", 2nd ed., DTU 2004 (algorithm 3.16).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ...solve.lm import ATOL, DAMPING, DAMPING_FLOOR, RTOL, damping_scale, gain_update, stopped
from .._residual import normal_terms
from . import MAX_STEPS_CODES, NONFINITE, SolveOutput
from .check import equilibrated_inv, gauss_newton_check

__all__ = ["solve", "solve_host", "solve_pool", "LMState", "trial_step", "advance", "DAMPING",
           "DAMPING_FLOOR", "RTOL", "ATOL"]

# DAMPING, DAMPING_FLOOR, RTOL, ATOL: the one rule's (:mod:`microfit.solve.lm`).


class LMState(NamedTuple):
    """The state of a Levenberg-Marquardt solve between two passes."""

    z: object
    """The current iterate (unconstrained)."""
    jtj: object
    """``J^T J`` at ``z``."""
    g: object
    """``J^T r`` at ``z``."""
    rss: object
    """``r^T r`` at ``z``."""
    mu: object
    """The damping."""
    nu: object
    """Nielsen's damping growth factor."""
    k: object
    """Passes so far (the first only evaluates the start)."""
    done: object
    """Whether a stopping rule holds."""


def _lanes(mask, like):
    """``mask`` (one value per lane) broadcast against ``like`` (lanes, then entries)."""
    return mask.reshape(mask.shape + (1,) * (like.ndim - mask.ndim))


def start(z0, damping, xp=jnp):
    """The state before the first pass (which evaluates the normal equations at ``z0``);
    ``z0`` is ``(P,)`` or ``(lanes, P)``, one independent solve per lane."""
    dtype = z0.dtype
    lanes, p = z0.shape[:-1], z0.shape[-1]
    return LMState(z=z0, jtj=xp.broadcast_to(xp.eye(p, dtype=dtype), lanes + (p, p)),
                   g=xp.zeros_like(z0), rss=xp.full(lanes, xp.inf, dtype),
                   mu=xp.full(lanes, damping, dtype), nu=xp.full(lanes, 2.0, dtype),
                   k=xp.zeros(lanes, int), done=xp.zeros(lanes, bool))


def trial_step(s, xp=jnp):
    """The damped step ``h`` solving ``(J^T J + mu diag(J^T J)) h = -J^T r`` (Marquardt's
    scaling, floored: :func:`~microfit.solve.lm.damping_scale`); zero on the first pass."""
    dtype = s.z.dtype
    scale = damping_scale(xp.diagonal(s.jtj, axis1=-2, axis2=-1), xp)
    damped = s.jtj + xp.eye(s.z.shape[-1], dtype=dtype) * (s.mu[..., None] * scale)[..., None, :]
    h = -xp.einsum("...ij,...j->...i", equilibrated_inv(damped, xp), s.g)
    return xp.where(_lanes(s.k == 0, h), xp.zeros_like(h), h).astype(dtype)


def advance(s, h, trial, limits, check, xp=jnp):
    """The state after evaluating the normal equations ``trial = (J^T J, J^T r, r^T r)`` at
    ``z + h``: the step accepted or not by its gain ratio, ``mu`` by Nielsen's update, and the
    stopping rules (``check``: the statistical rule, :func:`~.check.gauss_newton_check`).
    Every lane (leading axis) on its own."""
    dtype = s.z.dtype
    p = s.z.shape[-1]
    jtj_n, g_n, rss_n = trial
    first = s.k == 0
    predicted = -(2.0 * xp.sum(h * s.g, axis=-1) + xp.einsum("...i,...ij,...j->...", h, s.jtj, h))
    gain = gain_update(first, s.rss, rss_n, predicted, s.mu, s.nu, xp)
    pick = lambda new, old: xp.where(_lanes(gain.accept, new), new, old)  # noqa: E731
    z, jtj, g, rss = pick(s.z + h, s.z), pick(jtj_n, s.jtj), pick(g_n, s.g), pick(rss_n, s.rss)
    ok, _ = check(z, jtj, g, rss)
    done = stopped(first, gain, ok | (p == 0), predicted, rss,
                   step=xp.max(xp.abs(h), axis=-1, initial=0.0),
                   size=1.0 + xp.max(xp.abs(z), axis=-1, initial=0.0),
                   gradient=xp.max(xp.abs(g), axis=-1, initial=0.0), rtol=limits.rtol,
                   atol=limits.atol, xp=xp)
    return LMState(z=z.astype(dtype), jtj=jtj.astype(dtype), g=g.astype(dtype),
                   rss=xp.asarray(rss, dtype), mu=gain.mu, nu=gain.nu, k=s.k + 1, done=done)


def _output(s, xp):
    code = xp.where(s.done, 0, MAX_STEPS_CODES[1])
    code = xp.where(xp.isfinite(s.rss), code, NONFINITE)
    return SolveOutput(s.z, code, s.k - 1, s.jtj, s.g, s.rss)


def solve(limits, z0, problem, *, model, layout, loss, step_tol, absolute):
    """Levenberg-Marquardt from ``z0`` inside one program; returns a
    :class:`~microfit.fitting._solver.SolveOutput`.

    ``limits`` (:class:`~microfit.fitting._solver.Limits`) are arrays: the tolerances, the
    step cap and the initial damping change nothing that is compiled.

    Each pass evaluates :func:`~microfit.fitting._residual.normal_terms` at the trial point
    (:func:`trial_step`), which are the next linearisation when the step is accepted
    (:func:`advance`). ``mu`` follows Nielsen's gain-ratio update (Madsen, Nielsen & Tingleff
    2004, algorithm 3.16). Stops when the remaining Gauss-Newton step is below ``step_tol``
    standard errors (:func:`~.check.gauss_newton_check`), when the relative reduction of
    ``r^T r`` and the step are below ``rtol``, when the gradient is below ``atol``, or at
    ``max_steps``.
    """
    terms = partial(normal_terms, model, layout, loss)
    check = partial(gauss_newton_check, n_res=problem.n_res, absolute=absolute, step_tol=step_tol,
                    bounded=layout.bounded)

    # The linearisation is traced once, in the loop's body: its first pass (k = 0) only
    # evaluates the terms at z0 (a zero step, always accepted). Tracing it a second time
    # before the loop doubled the program (and its compile time) for one evaluation.
    def body(s):
        h = trial_step(s)
        return advance(s, h, terms(s.z + h, problem), limits, check)

    # One while loop, its body traced once: unrolling the first steps (as before 2026-12-16)
    # cost more compile time than it saved (benchmarks/results/fit_solver_notes.md).
    s = jax.lax.while_loop(lambda s: (s.k <= limits.max_steps) & ~s.done, body,
                           start(z0, limits.damping))
    return _output(s, jnp)


def solve_host(limits, z0, terms, *, n_res, bounded, absolute, step_tol):
    """:func:`solve`'s rule with the loop on the host, for one problem: ``terms(z)`` returns
    the normal equations ``(J^T J, J^T r, r^T r)`` as numpy arrays (summed over a table's row
    chunks by the caller); returns a :class:`~microfit.fitting._solver.SolveOutput` of numpy
    arrays (without ``values`` and ``dpdz``). :func:`solve_pool` with one lane."""
    def one(z, lanes):
        return tuple(np.asarray(t)[None] for t in terms(z[0]))

    out = solve_pool(limits, np.asarray(z0)[None], one, width=1,
                     n_res=np.asarray([n_res]), bounded=bounded, absolute=absolute,
                     step_tol=step_tol)
    return SolveOutput(*(None if x is None else x[0] for x in out))


def solve_pool(limits, z0, terms, *, width, n_res, bounded, absolute, step_tol):
    """:func:`solve`'s rule on the host for ``B`` independent problems (``z0``: ``(B, P)``)
    in a pool of ``width`` lanes: each pass evaluates ``terms(z, lanes)`` -- the normal
    equations of the problems ``lanes`` (``(width,)`` indices) at ``z`` (``(width, P)``), as
    numpy arrays with a leading lane axis -- and advances every lane; a lane whose problem
    stopped (the rule, or ``limits.max_steps``) takes the next problem, so one slow fit
    never holds the others back, and ``terms`` sees one shape (``width`` may exceed ``B``). A
    lane without a problem left evaluates a copy of a live one (ignored). Returns a
    :class:`~microfit.fitting._solver.SolveOutput` of ``(B, ...)`` numpy arrays."""
    z0 = np.asarray(z0)
    n, dtype = z0.shape[0], z0.dtype
    n_res = np.broadcast_to(np.asarray(n_res, np.float64), (n,))
    damping = np.asarray(limits.damping, dtype)
    max_steps = int(limits.max_steps)
    slots = np.minimum(np.arange(width), n - 1)
    queue = width
    live = np.arange(width) < n
    s = LMState(*(np.array(x) for x in start(z0[slots], damping, np)))
    results = [None] * n
    with np.errstate(all="ignore"):  # non-finite trials are rejected by the rule
        while live.any():
            lanes = np.where(live, slots, slots[np.argmax(live)])
            h = trial_step(s, np)
            trial = tuple(np.asarray(t, dtype) for t in terms(s.z + h, lanes))
            check = partial(gauss_newton_check, n_res=n_res[slots], absolute=absolute,
                            step_tol=step_tol, bounded=bounded, xp=np)
            new = advance(s, h, trial, limits, check, np)
            s = LMState(*(np.where(_lanes(live, a), a, b) for a, b in zip(new, s)))
            for k in np.flatnonzero(live & (s.done | (s.k > max_steps))):
                results[slots[k]] = LMState(*(x[k].copy() for x in s))
                if queue < n:
                    slots[k], queue = queue, queue + 1
                    fresh = start(z0[slots[k]], damping, np)
                    for field, value in zip(s, fresh):
                        field[k] = value
                else:
                    live[k] = False
    return _output(LMState(*(np.stack(x) for x in zip(*results))), np)
