"""The residual of a fit, its structured Jacobian, the normal equations and the objective.

Every function takes the static configuration ``(model, layout, loss)``, the unconstrained
free-parameter vector ``z`` (:class:`~._layout.Layout`) and the prepared
:class:`~._problem.Problem`. Residuals are per-channel 1-D arrays.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ..params import SPECS
from .losses import residual as loss_residual

__all__ = ["model_values", "residual", "columns", "jacobian", "residual_with_jacobian",
           "normal_terms", "normal_equations", "objective", "objective_jit"]


def model_values(model, params, geo):
    """The BRDF of ``model`` at ``params`` on a precomputed geometry, per channel.

    The one place fitting calls the model's geometry-level evaluation
    (:meth:`microfit.Model.traced_eval_geometry`).
    """
    return model.traced_eval_geometry(params, geo)


def _channels(model, loss, params, problem, chans):
    """The residuals of the channels ``chans`` at the constrained ``params`` (one model
    evaluation for all of them)."""
    f = model_values(model, params, problem.geo)
    return tuple(
        loss_residual(loss, f[c], problem.y[c], problem.eps[c], problem.cos_i,
                      problem.scale[c], problem.cauchy_c) * problem.norm * problem.rows
        for c in chans
    )


def residual(model, layout, loss, z, problem):
    """The scaled residual at ``z``: a tuple of per-channel ``(N,)`` arrays (0 on the
    padding rows of a padded problem)."""
    params = layout.unpack(z, problem.fixed)
    return _channels(model, loss, params, problem, range(len(problem.y)))


def objective(model, layout, loss, z, problem):
    """``r^T r`` of the scaled residual (a mean square), from per-channel 1-D sums."""
    return sum(jnp.sum(rc * rc) for rc in residual(model, layout, loss, z, problem))


@partial(jax.jit, static_argnames=("model", "layout", "loss"))
def objective_jit(z, problem, *, model, layout, loss):
    """:func:`objective`, jitted (call it through :func:`._compile.call`)."""
    return objective(model, layout, loss, z, problem)


def columns(model, layout, loss, z, problem):
    """Per channel, the residual and its nonzero Jacobian columns ``[(entry, dr_c/dz_entry)]``.

    One JVP per free parameter, with every other parameter a constant, so each tangent flows
    only through the terms that depend on it. A shared entry (the roughness) is differentiated
    once for every channel; the entry ``k`` of a per-channel colour (``f0[k]``, ...) touches
    channel ``k`` only (the sparsity is structural), so one JVP with a tangent of ones on
    every entry of the colour gives each channel its own column, and no column of another
    channel is stored or summed. This is several times faster on XLA:CPU than ``jax.jacfwd``
    of the whole residual, whose vmapped ``(P, N)`` tangents defeat fusion, and one JVP per
    parameter (not per entry) keeps the program, and its compile time, small (a colour costs
    one trace of the model, not one per channel). The
    chain rule through the bound transforms is the diagonal ``dp/dz``.
    """
    params = layout.unpack(z, problem.fixed)
    dpdz = layout.jacobian_diag(z)
    n_ch = len(problem.y)
    cols = [[] for _ in range(n_ch)]
    k = 0
    for name, size in zip(layout.names, layout.sizes):
        value = params[name]

        def single(t, name=name):
            return _channels(model, loss, dict(params, **{name: t}), problem, range(n_ch))

        _, tangents = jax.jvp(single, (value,), (jnp.ones_like(value),))
        if SPECS[name].colour and size > 1:
            # Channel c depends on entry c of a colour only, so the one JVP with a tangent of
            # ones on every entry gives each channel its own column.
            for c in range(n_ch):
                cols[c].append((k + c, tangents[c] * dpdz[k + c]))
        else:
            for c in range(n_ch):
                cols[c].append((k, tangents[c] * dpdz[k]))
        k += size
    values = _channels(model, loss, params, problem, range(n_ch))
    return [(values[c], cols[c]) for c in range(n_ch)]


def jacobian(model, layout, loss, z, problem):
    """Per-channel Jacobians ``dr_c/dz``, each ``(N, P)``, zero where :func:`columns` has
    no column."""
    out = []
    for r, cols in columns(model, layout, loss, z, problem):
        dense = [jnp.zeros_like(r)] * layout.size
        for k, col in cols:
            dense[k] = col
        out.append(jnp.stack(dense, axis=-1))
    return tuple(out)


def residual_with_jacobian(model, layout, loss, problem):
    """The residual ``(z, args) -> r(z)`` whose JVP is ``J dz`` with ``J`` from
    :func:`jacobian`.

    optimistix linearises the residual and lineax materialises that linear map by vmapping
    it; with this custom JVP the materialisation is a matrix product, not ``P`` vmapped
    passes through the BRDF.
    """

    @jax.custom_jvp
    def fn(z):
        return residual(model, layout, loss, z, problem)

    @fn.defjvp
    def fn_jvp(primals, tangents):
        (z,), (dz,) = primals, tangents
        jac = jacobian(model, layout, loss, z, problem)
        return fn(z), tuple(j @ dz for j in jac)

    return lambda z, _args: fn(z)


def normal_terms(model, layout, loss, z, problem):
    """``(J^T J, J^T r, r^T r)`` of the scaled residual, from :func:`columns`."""
    return normal_equations(columns(model, layout, loss, z, problem), layout.size, z.dtype)


def normal_equations(cols, p, dtype):
    """``(J^T J, J^T r, r^T r)`` from :func:`columns`' output ``cols`` (``p`` entries).

    Per channel, its nonzero columns stacked as ``A`` (``(N, E)``, ``E`` of the ``p`` entries)
    and ``A^T A``, ``A^T r`` as matrix products, added into the entries' rows and columns. On
    XLA:CPU with rows in chunks (:data:`~._problem.CHUNK_ROWS`) this is both faster and much
    smaller than one reduction per pair of columns, which XLA compiled as a fusion each
    (GGX anisotropic with diffuse, RGB: 76 fusions against 293, about a quarter less compile
    time and half the run time of a chunk; benchmarks/results/compile_notes.md). Each block is
    symmetrised, so ``J^T J`` is exactly symmetric whatever the order of the product's sums.
    """
    jtj = jnp.zeros((p, p), dtype)
    g = jnp.zeros((p,), dtype)
    rss = jnp.zeros((), dtype)
    for r, entries in cols:
        rss = rss + jnp.sum(r * r)
        if not entries:
            continue
        idx = np.array([i for i, _ in entries], dtype=np.int32)
        a = jnp.stack([c for _, c in entries], axis=-1)
        block = a.T @ a
        jtj = jtj.at[np.ix_(idx, idx)].add(0.5 * (block + block.T))  # exactly symmetric
        g = g.at[idx].add(a.T @ r)
    return jtj, g, rss
