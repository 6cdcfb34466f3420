"""The solvers of a least-squares fit, behind one jitted entry point (:data:`solve`).

``"lm"`` is microfit's Levenberg-Marquardt on the normal equations (:mod:`.lm`); the others
are optimistix's (:mod:`.optx`, imported only when one of them is chosen, so that
``import microfit`` never imports optimistix or lineax). One table, prepared in row chunks
(:class:`~.._problem.Chunks`), is solved by :func:`solve_chunks`: the Levenberg-Marquardt rule
looping on the host over one compiled chunk program (:data:`chunk_terms`), so no row count,
step cap or damping compiles anything new; the lanes of :func:`microfit.fit_batch` by the
same loop over one program of the pool's normal equations (:data:`stacked_terms`, which also
linearises the texel engine's solutions); :data:`solve` runs the optimistix solvers (and the
same LM rule, as its reference) inside one program. Every solver returns a
:class:`SolveOutput`; result codes are optimistix's numbering (:data:`SUCCESS`,
:data:`MAX_STEPS_CODES`, :data:`NONFINITE`).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import numpy as np

from ... import cache
from ...solve.constants import MAX_STEPS_CODES, NONFINITE, SUCCESS
from .._problem import BATCH_AXES, gather_lanes
from .._residual import columns, normal_equations, normal_terms
from ...choices import SOLVERS as SOLVERS  # the valid names (one home, import-free)

__all__ = ["SOLVERS", "Limits", "SolveOutput", "SOLVE_STATIC", "solve", "solve_impl", "SUCCESS",
           "MAX_STEPS_CODES", "NONFINITE", "message", "ChunkTerms", "chunk_terms",
           "solve_chunks", "stacked_terms", "stacked_terms_at", "POOL"]


# The result codes SUCCESS, MAX_STEPS_CODES, NONFINITE: :mod:`microfit.solve.constants`.

_MESSAGES = {
    MAX_STEPS_CODES[0]: "The maximum number of solver steps was reached. Try increasing "
                        "`max_steps`.",
    MAX_STEPS_CODES[1]: "The maximum number of steps was reached in the nonlinear solver. The "
                        "problem may not be solveable (e.g., a root-find on a function that "
                        "has no roots), or you may need to increase `max_steps`.",
    NONFINITE: "Nonfinite (inf or nan) values detected during solve.",
}


class Limits(NamedTuple):
    """The dynamic settings of a solve (arrays: changing them compiles nothing)."""

    rtol: object
    """Relative tolerance on the reduction of ``r^T r`` and on the step."""
    atol: object
    """Tolerance on the gradient ``J^T r``."""
    max_steps: object
    """Step cap (for an optimistix solver too, unless :func:`solve_impl` is given a static
    ``max_steps``: one program for every cap)."""
    damping: object
    """Initial damping of ``"lm"``."""


class SolveOutput(NamedTuple):
    """What a solve returns (arrays; batched solves add a leading axis to each)."""

    z: object
    """The unconstrained solution."""
    code: object
    """Result code (:data:`SUCCESS`, :data:`MAX_STEPS_CODES`, ...)."""
    steps: object
    """Solver steps taken."""
    jtj: object
    """``J^T J`` of the scaled residual at ``z``."""
    g: object
    """``J^T r`` at ``z``."""
    rss: object
    """``r^T r`` at ``z`` (the objective)."""
    values: object = None
    """The constrained free parameters at ``z`` (``{name: value}``)."""
    dpdz: object = None
    """``dp/dz`` of every entry at ``z`` (the delta method's diagonal Jacobian)."""
    residuals: object = None
    """``(N, C)`` the residual at ``z`` in the loss's units (:func:`solve_chunks`; ``None``
    from a solve inside one program)."""


def message(code):
    """The readable message of a result code (optimistix's wording)."""
    if code in _MESSAGES:
        return _MESSAGES[code]
    from . import optx

    return optx.message(code) or f"solver result {code}"


def solve_impl(limits, z0, problem, *, model, layout, loss, solver, step_tol=0.0,
               absolute=False, max_steps=None):
    """One solve from ``z0`` with the :class:`Limits` ``limits``; returns a
    :class:`SolveOutput`.

    ``solver="lm"`` is :func:`.lm.solve` (``step_tol`` and ``absolute`` configure its
    statistical stopping rule); the others are optimistix's, their step cap
    ``limits.max_steps`` (data), or a static ``max_steps`` when given.
    """
    if solver == "lm":
        from .lm import solve as lm_solve

        out = lm_solve(limits, z0, problem, model=model, layout=layout, loss=loss,
                       step_tol=step_tol, absolute=absolute)
    else:
        from . import optx

        cap = limits.max_steps if max_steps is None else max_steps
        z, code, steps = optx.solve(limits.rtol, limits.atol, z0, problem, model=model,
                                    layout=layout, loss=loss, solver=solver, max_steps=cap)
        out = SolveOutput(z, code, steps, *normal_terms(model, layout, loss, z, problem))
    return out._replace(values=layout.unpack(out.z, {}), dpdz=layout.jacobian_diag(out.z))


#: Static arguments of :data:`solve`.
SOLVE_STATIC = ("model", "layout", "loss", "solver", "step_tol", "absolute", "max_steps")

#: :func:`solve_impl`, jitted (call it through :func:`microfit.fitting._compile.call`).
solve = jax.jit(solve_impl, static_argnames=SOLVE_STATIC)


class ChunkTerms(NamedTuple):
    """The normal equations of one row chunk at ``z`` (sums over its rows), and the free
    parameters at ``z``."""

    jtj: object
    g: object
    rss: object
    values: object
    """The constrained free parameters (``{name: value}``)."""
    dpdz: object
    """``dp/dz`` of every entry."""
    residuals: object
    """``(CHUNK_ROWS, C)`` the residual in the loss's units (0 on padding rows): the verdict's
    lack-of-fit test reads it at the solution, without another program."""


def chunk_terms_impl(z, problem, *, model, layout, loss):
    """:func:`~.._residual.normal_terms` of one chunk and its residual, as :class:`ChunkTerms`."""
    cols = columns(model, layout, loss, z, problem)
    jtj, g, rss = normal_equations(cols, layout.size, z.dtype)
    residuals = jax.numpy.stack([r for r, _ in cols], axis=-1) / problem.norm
    return ChunkTerms(jtj, g, rss, layout.unpack(z, {}), layout.jacobian_diag(z), residuals)


#: :func:`chunk_terms_impl`, jitted (one program per configuration and dtype, any row count).
chunk_terms = jax.jit(chunk_terms_impl, static_argnames=("model", "layout", "loss"))


def stacked_terms_impl(z, lanes, problem, *, model, layout, loss):
    """:func:`chunk_terms_impl` of the tables ``lanes`` of a stacked problem
    (:func:`~.._problem.prepare_stacked`) at ``z`` (``(len(lanes), P)``), the tables gathered
    inside the program: the normal equations of a pool of :func:`microfit.fit_batch` lanes."""
    sub = gather_lanes(problem, lanes)
    one = partial(chunk_terms_impl, model=model, layout=layout, loss=loss)
    return jax.vmap(one, in_axes=(0, BATCH_AXES))(z, sub)


#: :func:`stacked_terms_impl`, jitted (one program per configuration, dtype, lane count and
#: row bucket).
stacked_terms = jax.jit(stacked_terms_impl, static_argnames=("model", "layout", "loss"))


#: The lanes of :func:`microfit.fit_batch`'s pool (its ``pool`` argument's default).
POOL = 128


def stacked_terms_at(z, problem, *, model, layout, loss, width):
    """:class:`ChunkTerms` (numpy, leading axis: tables) of the first ``len(z)`` tables of a
    stacked problem at their ``z`` (``(T, P)``), ``width`` tables a call of
    :data:`stacked_terms` (the shape of the pool that solved them: no other program)."""
    z = np.asarray(z)
    n = z.shape[0]
    static = dict(model=model, layout=layout, loss=loss)
    parts = []
    for first in range(0, n, width):
        lanes = np.minimum(np.arange(first, first + width), n - 1)
        parts.append(jax.device_get(cache.call(stacked_terms, static, z[lanes], lanes, problem)))
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[:n], *parts)


def solve_chunks(limits, z0, chunks, *, model, layout, loss, step_tol, absolute, family=None):
    """``"lm"`` on one table's row chunks: :func:`.lm.solve_host` with the normal equations
    summed over the chunks (every chunk dispatched before the one transfer back); returns a
    :class:`SolveOutput` of numpy arrays.

    With a :class:`~.._family.Family` the chunk program is the family's, its normal
    equations projected on the variant's entries (:meth:`~.._family.Family.project`).
    """
    from .lm import solve_host

    if family is None:
        full, own = (lambda z: z), dict(model=model, layout=layout)
    else:
        full, own = family.full, dict(model=family.model, layout=family.layout)
    # Every chunk has the same shapes: one executable, looked up once.
    program = cache.compiled(chunk_terms, dict(own, loss=loss), full(z0), chunks.parts[0])

    def terms(z):  # per step only the normal equations come back to the host
        outs = jax.device_get([program(full(z), part)[:3] for part in chunks.parts])
        jtj, g, rss = (sum(o[k] for o in outs) for k in range(3))
        return (jtj, g, rss) if family is None else (*family.project(jtj, g), rss)

    out = solve_host(limits, z0, terms, n_res=chunks.n_res, bounded=layout.bounded,
                     absolute=absolute, step_tol=step_tol)
    last = jax.device_get([program(full(out.z), part) for part in chunks.parts])
    rows = np.concatenate([part.residuals for part in last])[: chunks.n_rows]
    if family is None:
        return out._replace(values=last[0].values, dpdz=last[0].dpdz, residuals=rows)
    values, dpdz = jax.device_get((layout.unpack(out.z, {}), layout.jacobian_diag(out.z)))
    return out._replace(values=values, dpdz=dpdz, residuals=rows)
