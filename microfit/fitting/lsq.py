"""Least-squares fitting of a :class:`microfit.Model` to a :class:`MeasurementTable`.

The solver works on the free parameters mapped to unconstrained reals
(:mod:`microfit.params`); fixed parameters are data, not variables. Everything that does not
depend on the parameters (half vectors, cosines, the log of the data) is computed once per
table (:func:`_data_args`). The residual is returned per channel as 1-D arrays (XLA:CPU
reduces three 1-D arrays much faster than one (N, 3) array) and scaled by ``1/sqrt(N C)``,
so the objective is a mean square whatever the table size.

The default solver ``"lm"`` is Levenberg-Marquardt on the normal equations
(:func:`_lm_impl`): one pass over the data per step, with ``J^T J`` built from the
structurally nonzero Jacobian columns only. optimistix's Levenberg-Marquardt
(``"optimistix-lm"``), Gauss-Newton, Dogleg and BFGS are selectable; at N = 10^5 they take
2-3x as many passes (benchmarks/results/fit.md).

The fit runs coarse to fine: a data-driven grid initialisation and a small multi-start on a
subsample, then the best start refined on the whole table. Convergence is checked at the
end, independently of the solver's own flag: the remaining Gauss-Newton step must be small
against the standard errors (a solver that rejects every step and reports success at its
starting point is caught here).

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
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import lineax as lx
import optimistix as optx

from .. import fresnel as _fresnel
from ..data import MeasurementTable
from ..model import Model, geometry
from ..params import SPECS, at_bound, d_from_unconstrained, from_unconstrained, to_unconstrained
from . import _compile
from .losses import CAUCHY_EFFICIENCY, LOSSES, data_term, residual_from_term
from .result import FitResult

__all__ = ["fit", "SOLVERS", "ConvergenceWarning", "Layout"]

SOLVERS = ("lm", "optimistix-lm", "gauss-newton", "dogleg", "bfgs")

#: Default log floor, relative to each channel's largest value.
LOG_FLOOR = 1e-6

#: Roughness values of the grid initialisation (anisotropic candidates are also stretched
#: and rotated, :func:`_grid_shapes`).
GRID_ALPHAS = tuple(float(a) for a in np.geomspace(2e-3, 0.9, 14))

#: Tables larger than this are fitted coarse to fine (a subsample first).
COARSE_SIZE = 2000


class ConvergenceWarning(UserWarning):
    """The fit did not converge (its diagnostics say why)."""


class _LevenbergMarquardt(optx.AbstractGaussNewton):
    """optimistix's Levenberg-Marquardt (damped Newton descent in a classical trust region),
    with trust-region constants tuned for these fits (see ``TRUST_REGION``)."""

    rtol: float
    atol: float
    norm: object
    descent: optx.DampedNewtonDescent
    search: optx.ClassicalTrustRegion
    verbose: object

    def __init__(self, rtol, atol, linear_solver):
        self.rtol = rtol
        self.atol = atol
        self.norm = optx.max_norm
        self.descent = optx.DampedNewtonDescent(linear_solver=linear_solver)
        self.search = optx.ClassicalTrustRegion(**TRUST_REGION)
        self.verbose = lambda **kwargs: None


#: optimistix's defaults grow the trust radius only when the actual reduction is 99 % of the
#: predicted one, so a fit from a grid start crawled for tens of steps with the damping
#: stuck near its initial value; More (1978) uses 0.75/0.25.
TRUST_REGION = dict(high_cutoff=0.75, low_cutoff=0.25, high_constant=3.5, low_constant=0.25)


def _solver(name, rtol, atol, dtype):
    if name == "optimistix-lm":
        # Normal equations (Cholesky of J^T J + lambda I) in float64: P is small and the
        # system well conditioned; QR in float32, where squaring the condition number hurts.
        linear = lx.Normal(lx.Cholesky()) if dtype == jnp.float64 else lx.QR()
        return _LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=linear)
    if name == "gauss-newton":
        linear = lx.Normal(lx.Cholesky()) if dtype == jnp.float64 else lx.QR()
        return optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=linear)
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    raise ValueError(f"unknown solver {name!r}; valid: {', '.join(map(repr, SOLVERS))}")


@dataclass(frozen=True)
class Layout:
    """Static description of the free-parameter vector: names and sizes, in order."""

    names: tuple
    sizes: tuple

    @property
    def size(self):
        return sum(self.sizes)

    @property
    def entry_names(self):
        """The parameter name of every entry of the vector."""
        return tuple(name for name, size in zip(self.names, self.sizes) for _ in range(size))

    @property
    def labels(self):
        """One label per entry of the vector, e.g. ``("alpha", "f0[0]", "f0[1]", "f0[2]")``."""
        out = []
        for name, size in zip(self.names, self.sizes):
            colour = SPECS[name].colour
            out += [f"{name}[{i}]" for i in range(size)] if colour else [name]
        return tuple(out)

    def split(self, z):
        """The vector as ``{name: slice of z}`` (scalars 0-d, colours 1-d)."""
        out, start = {}, 0
        for name, size in zip(self.names, self.sizes):
            part = z[start : start + size]
            out[name] = part if SPECS[name].colour else part[0]
            start += size
        return out

    def unpack(self, z, fixed):
        """Constrained parameter dict from the unconstrained vector and the fixed values."""
        params = dict(fixed)
        for name, zi in self.split(z).items():
            params[name] = from_unconstrained(name, zi)
        return params

    def pack(self, params):
        """Unconstrained vector from a (constrained) parameter dict."""
        parts = [
            jnp.atleast_1d(to_unconstrained(name, jnp.asarray(params[name])))
            for name in self.names
        ]
        return jnp.concatenate(parts) if parts else jnp.zeros((0,))

    def jacobian_diag(self, z):
        """``dp/dz`` for every entry (the transforms act element-wise)."""
        parts = [
            jnp.atleast_1d(d_from_unconstrained(name, zi)) for name, zi in self.split(z).items()
        ]
        return jnp.concatenate(parts)


# ---------------------------------------------------------------------- jitted core
def _residual_fn(model, layout, loss, z, args):
    fixed, geo, y, term, eps, cos_i, scale, cauchy_c, norm = args
    params = layout.unpack(z, fixed)
    f = model._eval_geometry(params, geo)
    return tuple(
        residual_from_term(loss, f[c], term[c], eps[c], cos_i, scale[c], cauchy_c) * norm
        for c in range(len(y))
    )


def _columns(model, layout, loss, z, args):
    """Per channel, the residual and its nonzero Jacobian columns ``[(entry, dr_c/dz_entry)]``.

    One JVP per free entry and channel, with every other parameter a constant, so each
    tangent flows only through the terms that depend on it. The sparsity is structural: the
    entry ``k`` of a per-channel colour (``f0[k]``, ...) touches channel ``k`` only, so it is
    never differentiated, stored or summed for the other channels (the shared roughness
    touches all). This is several times faster on XLA:CPU than ``jax.jacfwd`` of the whole
    residual, whose vmapped ``(P, N)`` tangents defeat fusion. The chain rule through the
    bound transforms is the diagonal ``dp/dz``.
    """
    fixed, geo, y, term, eps, cos_i, scale, cauchy_c, norm = args
    params = layout.unpack(z, fixed)
    dpdz = layout.jacobian_diag(z)

    def res_of(p, c):
        f = model._eval_geometry(p, geo)
        return residual_from_term(loss, f[c], term[c], eps[c], cos_i, scale[c], cauchy_c) * norm

    out = []
    for c in range(len(y)):
        cols, k = [], 0
        for name, size in zip(layout.names, layout.sizes):
            colour = SPECS[name].colour
            for j in range(size):
                if colour and size > 1 and j != c:
                    k += 1
                    continue
                value = params[name][j] if colour else params[name]

                def single(t, name=name, j=j, colour=colour, c=c):
                    q = dict(params)
                    q[name] = params[name].at[j].set(t) if colour else t
                    return res_of(q, c)

                _, col = jax.jvp(single, (value,), (jnp.ones_like(value),))
                cols.append((k, col * dpdz[k]))
                k += 1
        out.append((res_of(params, c), cols))
    return out


def _jacobian(model, layout, loss, z, args):
    """Per-channel Jacobians ``dr_c/dz``, each ``(N, P)``, zero where :func:`_columns` has
    no column."""
    out = []
    for r, cols in _columns(model, layout, loss, z, args):
        dense = [jnp.zeros_like(r)] * layout.size
        for k, col in cols:
            dense[k] = col
        out.append(jnp.stack(dense, axis=-1))
    return tuple(out)


def _residual_with_jacobian(model, layout, loss, args):
    """The residual ``z -> r(z)`` whose JVP is ``J dz`` with ``J`` from :func:`_jacobian`.

    optimistix linearises the residual and lineax materialises that linear map by vmapping
    it; with this custom JVP the materialisation is a matrix product, not ``P`` vmapped
    passes through the BRDF.
    """

    @jax.custom_jvp
    def fn(z):
        return _residual_fn(model, layout, loss, z, args)

    @fn.defjvp
    def fn_jvp(primals, tangents):
        (z,), (dz,) = primals, tangents
        jac = _jacobian(model, layout, loss, z, args)
        return fn(z), tuple(j @ dz for j in jac)

    return lambda z, _args: fn(z)


def _normal_terms(model, layout, loss, z, args):
    """``(J^T J, J^T r, r^T r)`` of the scaled residual, from :func:`_columns`.

    Built from 1-D sums of products of the nonzero columns, channel by channel, which XLA
    fuses with the computation of the columns (a stacked ``(N, P)`` matrix product was
    slower here, and the dense form sums products of columns known to be zero).
    """
    p = layout.size
    dtype = z.dtype
    jtj = [[jnp.zeros((), dtype)] * p for _ in range(p)]
    g = [jnp.zeros((), dtype)] * p
    rss = jnp.zeros((), dtype)
    for r, cols in _columns(model, layout, loss, z, args):
        for a, (ia, ca) in enumerate(cols):
            g[ia] = g[ia] + jnp.sum(ca * r)
            for ib, cb in cols[a:]:
                v = jnp.sum(ca * cb)
                jtj[ia][ib] = jtj[ia][ib] + v
                if ib != ia:
                    jtj[ib][ia] = jtj[ib][ia] + v
        rss = rss + jnp.sum(r * r)
    return jnp.stack([jnp.stack(row) for row in jtj]), jnp.stack(g), rss


def _resolution(dtype):
    """Relative size of a step too small to matter: ``1e-7``, or 16 ulps of ``dtype``
    (float32 cannot represent a point closer to the optimum than that)."""
    return max(1e-7, 16.0 * float(np.finfo(dtype).eps))


def _equilibrated_inv(a):
    """Inverse of a symmetric positive definite ``a`` via its unit-diagonal scaling
    ``D^-1/2 a D^-1/2``: in float32 the plain inverse of ``J^T J`` (condition ~1e6 here) lost
    the convergence check's step to rounding, the scaled one is a correlation matrix."""
    d = jnp.sqrt(jnp.maximum(jnp.diagonal(a), jnp.finfo(a.dtype).tiny))
    return jnp.linalg.inv(a / (d[:, None] * d[None, :])) / (d[:, None] * d[None, :])


def _gauss_newton_check(z, jtj, g, rss, *, n_res, absolute, step_tol, bounded):
    """The statistical convergence check of :func:`_assess`, in JAX (one problem).

    Returns ``(ok, step)``: whether the remaining Gauss-Newton step is below ``step_tol``
    standard errors (or negligible) for every entry not held on a bound, and that step.
    """
    p = z.shape[0]
    bound = jnp.asarray(bounded) & (jnp.abs(jnp.cos(z)) < 1e-3)
    keep = ~bound
    a = jnp.where(keep[:, None] & keep[None, :], jtj, jnp.eye(p, dtype=jtj.dtype))
    inv = _equilibrated_inv(a)
    step = -inv @ jnp.where(keep, g, 0.0)
    var = jnp.diag(inv) / n_res if absolute else jnp.diag(inv) * rss / max(n_res - p, 1)
    sd = jnp.sqrt(jnp.maximum(var, 0.0))
    in_sd = jnp.where(keep, jnp.abs(step) / jnp.maximum(sd, 1e-300), 0.0)
    tiny = (jnp.abs(step) <= _resolution(z.dtype) * (1.0 + jnp.abs(z))) | bound
    ok = jnp.all((in_sd < step_tol) | tiny) & jnp.isfinite(rss) & jnp.all(jnp.isfinite(step))
    return ok, step


def _lm_impl(rtol, atol, z0, args, *, model, layout, loss, max_steps, step_tol, absolute,
             damping=1e-3):
    """Levenberg-Marquardt on the normal equations, one pass over the data per step.

    Each step solves ``(J^T J + mu diag(J^T J)) h = -J^T r`` (Marquardt's scaling, so the
    damping is invariant to the units of the parameters) and evaluates :func:`_normal_terms`
    at the trial point, which are reused as the next linearisation when the step is
    accepted. ``mu`` follows Nielsen's gain-ratio update (Madsen, Nielsen & Tingleff 2004,
    algorithm 3.16). Stops when the remaining Gauss-Newton step is below ``step_tol``
    standard errors (:func:`_gauss_newton_check`), when the relative reduction of ``r^T r``
    and the step are below ``rtol``, when the gradient is below ``atol``, or at
    ``max_steps``. Returns what :func:`_solve_impl` returns.
    """
    terms = partial(_normal_terms, model, layout, loss)
    n_res = sum(int(np.prod(yc.shape)) for yc in args[2])
    check = partial(_gauss_newton_check, n_res=n_res, absolute=absolute, step_tol=step_tol,
                    bounded=tuple(n != "rotation" for n in layout.entry_names))
    dtype = z0.dtype
    p = z0.shape[0]
    jtj0, g0, rss0 = terms(z0, args)
    ok0, _ = check(z0, jtj0, g0, rss0)
    tiny = jnp.asarray(jnp.finfo(dtype).tiny, dtype)

    def cond(state):
        return (state["k"] < max_steps) & ~state["done"]

    def body(state):
        z, jtj, g, rss, mu, nu = (state[k] for k in ("z", "jtj", "g", "rss", "mu", "nu"))
        diag = jnp.diagonal(jtj)
        scale = jnp.maximum(diag, DAMPING_FLOOR * jnp.max(diag) + tiny)
        h = -_equilibrated_inv(jtj + mu * jnp.diag(scale)) @ g
        z_new = z + h
        jtj_n, g_n, rss_n = terms(z_new, args)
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
    # The first steps unrolled (each skipped once done): XLA:CPU runs a pass over the data
    # ~1.4x slower inside a while loop than at the top level (measured at N = 10^5), and a
    # fit from a good start needs only a few steps.
    for _ in range(min(LM_UNROLL, max_steps)):
        state = jax.lax.cond(cond(state), body, lambda st: st, state)
    state = jax.lax.while_loop(cond, body, state)
    code = jnp.where(state["done"], 0, _MAX_STEPS_CODES[1])
    code = jnp.where(jnp.isfinite(state["rss"]), code, _NONFINITE_CODE)
    return state["z"], code, state["k"], state["jtj"], state["g"], state["rss"]


def _solve_impl(rtol, atol, z0, args, *, model, layout, loss, solver, max_steps,
                step_tol=0.0, absolute=False, damping=1e-3):
    """One solve from ``z0``; returns ``(z, result code, steps, J^T J, J^T r, r^T r)``.

    ``solver="lm"`` is :func:`_lm_impl`; the others are optimistix's. ``step_tol`` and
    ``absolute`` configure the statistical stopping rule of ``"lm"``, ``damping`` its
    initial damping.
    """
    if solver == "lm":
        return _lm_impl(rtol, atol, z0, args, model=model, layout=layout, loss=loss,
                        max_steps=max_steps, step_tol=step_tol, absolute=absolute,
                        damping=damping)
    fn = _residual_with_jacobian(model, layout, loss, args)
    sol = optx.least_squares(
        fn, _solver(solver, rtol, atol, z0.dtype), z0, args=None, max_steps=max_steps,
        throw=False,
    )
    z = sol.value
    jtj, g, rss = _normal_terms(model, layout, loss, z, args)
    return z, sol.result._value, sol.stats["num_steps"], jtj, g, rss


_SOLVE_STATIC = ("model", "layout", "loss", "solver", "max_steps", "step_tol", "absolute",
                 "damping")
_solve = jax.jit(_solve_impl, static_argnames=_SOLVE_STATIC)


@partial(jax.jit, static_argnames=("model", "layout", "loss"))
def _objective(z, args, *, model, layout, loss):
    r = _residual_fn(model, layout, loss, z, args)
    return sum(jnp.sum(rc * rc) for rc in r)


# ---------------------------------------------------------------------- helpers
def _as_fixed(model, fix, n_channels):
    fixed = {}
    for name, value in (fix or {}).items():
        allowed = model.param_names + model.optional_param_names
        if name not in allowed:
            raise ValueError(
                f"cannot fix {name!r}: not a parameter of {model!r}; its parameters: "
                + ", ".join(allowed)
            )
        arr = np.asarray(value, dtype=np.float64)
        if SPECS[name].colour:
            arr = np.broadcast_to(np.atleast_1d(arr), (n_channels,)).copy()
        elif arr.ndim != 0:
            raise ValueError(f"fixed {name} must be a scalar, got {value!r}")
        spec = SPECS[name]
        if name != "rotation" and (np.any(arr < spec.lower) or np.any(arr > spec.upper)):
            raise ValueError(f"fixed {name}={value!r} is outside [{spec.lower}, {spec.upper}]")
        fixed[name] = arr
    return fixed


def _host_terms(table, loss, log_floor):
    """The log floor ``eps`` (per channel) and the per-sample ``scale`` (or ``None``)."""
    y = table.values
    c = y.shape[1]
    if log_floor is None:
        peak = np.array([y[:, k].max() for k in range(c)])  # 8x faster than axis=0
        eps = LOG_FLOOR * np.where(peak > 0, peak, 1.0)
    else:
        eps = np.broadcast_to(np.asarray(log_floor, np.float64), (c,)).copy()
    scale = None
    if table.sigma is not None:
        if loss == "sigma":
            scale = 1.0 / table.sigma
        elif loss in ("log", "relative", "robust"):
            scale = (y + eps) / table.sigma
        else:  # cosine with known sigma on y: the ML residual is (f - y) / sigma
            scale = 1.0 / (table.sigma * np.maximum(table.wi[:, 2:3], 1e-12))
    elif loss == "sigma":
        raise ValueError("loss='sigma' needs per-sample sigma in the table")
    if table.weight is not None:
        scale = (1.0 if scale is None else scale) * np.sqrt(table.weight)[:, None]
    return eps, scale


def _data_args(table, loss, fixed, log_floor, cauchy_c, dtype):
    """The data of a fit as device arrays, everything parameter-independent precomputed:
    ``(fixed, geometry, y, data term, eps, cos_i, scale, cauchy_c, norm)``.

    ``y``, the :func:`~microfit.fitting.losses.data_term` and ``scale`` are tuples of per-channel
    1-D arrays; ``scale`` (and ``cos_i``, used by the cosine loss only) are scalars when the
    table has no sigma and no weight.
    """
    return _data_args_stacked([table], loss, fixed, log_floor, cauchy_c, dtype, stacked=False)


def _data_args_stacked(tables, loss, fixed, log_floor, cauchy_c, dtype, stacked=True):
    """:func:`_data_args` of equally sized tables with a leading batch axis (one device
    transfer and one compiled preparation for all of them)."""
    n, c = tables[0].values.shape
    host = [_host_terms(t, loss, log_floor) for t in tables]
    eps = np.stack([e for e, _ in host])
    to = partial(_to_device, dtype=dtype)
    stack = lambda xs: np.stack(xs) if stacked else xs[0]  # noqa: E731
    wi, wo, y = (stack([getattr(t, k) for t in tables]) for k in ("wi", "wo", "values"))
    prep = _prepare_batch_jit if stacked else _prepare_jit
    geo, y_cols, term, cos_i = prep(to(wi), to(wo), to(y), to(stack(list(eps))), loss=loss)
    batch = (len(tables),) if stacked else ()
    if all(s is None for _, s in host):
        scale_cols = tuple(jnp.ones(batch, dtype) for _ in range(c))
    else:
        scale = stack([np.ones((n, c)) if s is None else np.broadcast_to(s, (n, c))
                       for _, s in host])
        scale_cols = tuple(to(scale[..., k]) for k in range(c))
    return (
        {k: to(v) for k, v in fixed.items()},
        geo,
        y_cols,
        term,
        to(stack(list(eps))),
        cos_i if loss == "cosine" else jnp.ones(batch, dtype),
        scale_cols,
        to(1.0 if cauchy_c is None else cauchy_c),
        to(1.0 / math.sqrt(n * c)),
    )


def _to_device(x, dtype):
    """``x`` on the default device as ``dtype`` (``jax.device_put`` of a host array is ~4x
    faster than ``jnp.asarray`` for large tables)."""
    if isinstance(x, jax.Array):
        return x.astype(dtype)
    return jax.device_put(np.asarray(x, dtype=np.dtype(dtype)))


def _split(a):
    return tuple(a[:, k] for k in range(a.shape[1]))


def _prepare(wi, wo, y, eps, *, loss):
    """Geometry (:func:`microfit.model.geometry`), per-channel data and data terms."""
    y_cols = _split(y)
    term = tuple(data_term(loss, yc, eps[k]) for k, yc in enumerate(y_cols))
    return geometry(wi, wo), y_cols, term, wi[:, 2]


_prepare_jit = jax.jit(_prepare, static_argnames="loss")


@partial(jax.jit, static_argnames="loss")
def _prepare_batch_jit(wi, wo, y, eps, *, loss):
    """:func:`_prepare` of a stack of tables."""
    return jax.vmap(partial(_prepare, loss=loss))(wi, wo, y, eps)


def _subsample_rows(n_samples, n, seed):
    """Sorted indices of a random subsample of ``n`` of ``n_samples`` rows (all if fewer)."""
    if n_samples <= n:
        return None
    return np.sort(np.random.default_rng(seed).choice(n_samples, n, replace=False))


def _subsample(table, n, seed, idx=None):
    idx = _subsample_rows(table.n_samples, n, seed) if idx is None else idx
    if idx is None:
        return table
    return MeasurementTable(
        wi=table.wi[idx],
        wo=table.wo[idx],
        values=table.values[idx],
        sigma=None if table.sigma is None else table.sigma[idx],
        weight=None if table.weight is None else table.weight[idx],
        channels=table.channels,
    )


def _grid_shapes(model):
    """``(alpha index, shape)`` of every grid candidate, in the order of the grid.

    The shape is ``(ratio, rotation)`` of an anisotropic candidate (``None`` isotropic).
    """
    shapes = [None]
    if model.anisotropic:
        shapes = [(1.0, 0.0)] + [(ratio, rot) for ratio in (2.5, 1 / 2.5)
                                 for rot in (0.0, math.pi / 4, -math.pi / 4)]
    return [(i, shape) for i in range(len(GRID_ALPHAS)) for shape in shapes]


def _roughness_candidates(model, fixed):
    """A grid of starting roughness values (anisotropic: also stretched and rotated)."""
    out = []
    for i, shape in _grid_shapes(model):
        a = GRID_ALPHAS[i]
        if shape is None:
            out.append({"alpha": a})
        else:
            ratio, rot = shape
            out.append({"alpha_x": a * math.sqrt(ratio), "alpha_y": a / math.sqrt(ratio),
                        "rotation": rot})
    for cand in out:
        for name in list(cand):
            if name in fixed:
                cand[name] = float(fixed[name])
            elif name != "rotation":
                cand[name] = float(np.clip(cand[name], 1.2e-4, 0.99))
    return out


def _grid_minima(model, objs):
    """Indices of the local minima of the grid objective, best first.

    Two candidates are neighbours when their roughness is one grid step apart (or equal) and
    they have the same shape, or one of them is isotropic; a candidate is a local minimum
    when no neighbour is better (ties broken by the order of the grid). Neighbouring
    candidates lie in one basin of the objective, so only the distinct minima are worth a
    start of their own.
    """
    cells = _grid_shapes(model)
    minima = []
    for i, (ai, si) in enumerate(cells):
        better = any(
            (objs[j], j) < (objs[i], i)
            for j, (aj, sj) in enumerate(cells)
            if j != i and abs(ai - aj) <= 1 and (si == sj or si in (None, (1.0, 0.0))
                                                  or sj in (None, (1.0, 0.0)))
        )
        if not better:
            minima.append(i)
    return sorted(minima, key=lambda i: (objs[i], i))


def _colour_init(model, rough, fixed, geo, y):
    """Closed-form colour parameters for one roughness candidate (relative linear LS).

    With Schlick Fresnel the BRDF is linear in F0 and in the diffuse albedo:
    ``f = B0 + F0 B1 + rho / pi``; ``B0`` and ``B1`` come from evaluating the model itself at
    F0 = 0 and 1, so no formula is repeated here. Residuals are weighted by ``1/y`` (close
    to the log loss). Conductor and dielectric starts are mapped from that F0. Pure JAX:
    vmapped over candidates (and tables, in batch fits).
    """
    c_count = len(y)
    schlick = Model(ndf=model.ndf, anisotropic=model.anisotropic, masking=model.masking,
                    fresnel="schlick", roughness_convention=model.roughness_convention)
    dtype = y[0].dtype
    base = {k: rough[k] for k in (("alpha_x", "alpha_y", "rotation") if model.anisotropic
                                  else ("alpha",))}
    if model.fresnel == "schlick" and "f90" in fixed:
        base["f90"] = fixed["f90"]
    b0 = schlick._eval_geometry(dict(base, f0=jnp.zeros(c_count, dtype)), geo)
    b1 = schlick._eval_geometry(dict(base, f0=jnp.ones(c_count, dtype)), geo)
    fit_f0 = not (model.fresnel == "schlick" and "f0" in fixed)
    fit_rho = model.diffuse and "diffuse_albedo" not in fixed
    f0s, rhos = [], []
    for c in range(c_count):
        a1 = b1[c] - b0[c]
        w = 1.0 / jnp.maximum(y[c], 1e-12 * jnp.max(y[c]))
        target = y[c] - b0[c]
        f0 = fixed["f0"][c] if not fit_f0 else None
        rho = fixed["diffuse_albedo"][c] if (model.diffuse and not fit_rho) else jnp.zeros((), dtype)
        if f0 is not None:
            target = target - f0 * a1
        if model.diffuse and not fit_rho:
            target = target - rho / math.pi
        wa, wd, wt = w * a1, w / math.pi, w * target
        if fit_f0 and fit_rho:
            m11, m12, m22 = wa @ wa, wa @ wd, wd @ wd
            r1, r2 = wa @ wt, wd @ wt
            det = m11 * m22 - m12 * m12
            f0 = (m22 * r1 - m12 * r2) / det
            rho = (m11 * r2 - m12 * r1) / det
        elif fit_f0:
            f0 = (wa @ wt) / (wa @ wa)
        elif fit_rho:
            rho = (wd @ wt) / (wd @ wd)
        f0s.append(f0)
        rhos.append(rho)
    f0 = jnp.clip(jnp.nan_to_num(jnp.stack(f0s), nan=0.5), 0.02, 0.98)
    rho = jnp.clip(jnp.nan_to_num(jnp.stack(rhos), nan=0.1), 0.01, 0.95)
    out = dict(base)
    out.pop("f90", None)
    if model.fresnel == "schlick":
        out["f0"] = f0
    elif model.fresnel == "conductor":
        out["eta"] = jnp.ones(c_count, dtype)
        out["k"] = jnp.clip(2.0 * jnp.sqrt(f0 / (1.0 - f0)), 0.05, 15.0)
    else:
        out["eta"] = jnp.clip(_fresnel.ior_from_f0(jnp.minimum(f0, 0.5)), 1.01, 9.0)
    if model.diffuse:
        out["diffuse_albedo"] = rho
    return out


def _grid_starts(rough, args, *, model, layout, loss):
    """Unconstrained starts and their objectives for a stack of roughness candidates."""
    fixed, geo, y = args[:3]

    def one(r):
        params = dict(_colour_init(model, r, fixed, geo, y))
        params.update(fixed)
        z = layout.pack(params)
        res = _residual_fn(model, layout, loss, z, args)
        return z, sum(jnp.sum(rc * rc) for rc in res)

    return jax.vmap(one)(rough)


_grid_starts_jit = jax.jit(_grid_starts, static_argnames=("model", "layout", "loss"))


def _stack_candidates(model, fixed, dtype):
    cands = _roughness_candidates(model, fixed)
    return {k: jnp.asarray([c[k] for c in cands], dtype) for k in cands[0]}


def _check_inputs(table, model, loss, solver):
    if not isinstance(table, MeasurementTable):
        raise TypeError(f"table must be a MeasurementTable, got {type(table).__name__}")
    if not isinstance(model, Model):
        raise TypeError(f"model must be a microfit.Model, got {type(model).__name__}")
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}; valid: {', '.join(map(repr, LOSSES))}")
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; valid: {', '.join(map(repr, SOLVERS))}")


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
    rtol=1e-8,
    atol=1e-10,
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
        How many distinct local minima of the grid objective (:func:`_grid_minima`; one start
        per basin, so a unimodal problem gets one) are refined on the coarse subsample. The
        best grid start is solved to convergence; each further one gets ``PROBE_STEPS``
        steps and is abandoned (``diagnostics["starts"][i]["abandoned"]``) if it is still
        worse than the best so far.
    coarse : int or None
        Subsample size of the coarse stage (tables larger than this are fitted coarse to
        fine); ``None`` fits the whole table from the start.
    dtype : {"float64", "float32"}
    rtol, atol, max_steps : solver tolerances and step cap (optimistix's Cauchy termination).
    log_floor : float or array, optional
        ``eps`` of the log residual (per channel): below it residuals become absolute
        rather than relative. Default ``LOG_FLOOR = 1e-6`` times each channel's largest
        value (a median-based floor failed on specular tables whose median is ~1e-17).
    robust_scale : float, optional
        Cauchy scale ``c`` of the robust loss; default ``2.385`` times the MAD-based
        standard deviation of the log residuals of a preliminary log fit.
    refine_steps : int
        For solvers other than ``"lm"``: Gauss-Newton steps on the whole table after the
        coarse stage (more only if needed). ``"lm"`` refines with itself, nearly undamped,
        and stops as soon as the convergence check holds.
    step_tol : float
        Convergence check: the remaining Gauss-Newton step must be below ``step_tol``
        standard errors for every free parameter.
    strict : bool
        Raise :class:`RuntimeError` instead of warning when the fit did not converge.

    Returns
    -------
    FitResult
    """
    _check_inputs(table, model, loss, solver)
    if dtype not in ("float64", "float32"):
        raise ValueError(f"unknown dtype {dtype!r}; valid: 'float64', 'float32'")
    t_start = time.perf_counter()
    fixed = _as_fixed(model, fix, table.n_channels)
    free = [n for n in model.param_names if n not in fixed]
    sizes = tuple(table.n_channels if SPECS[n].colour else 1 for n in free)
    layout = Layout(tuple(free), sizes)
    if layout.size == 0:
        raise ValueError("every parameter is fixed: nothing to fit")

    if loss == "robust" and robust_scale is None:
        prelim = fit(table, model, "log", fix, solver=solver, init=init, starts=starts,
                     coarse=coarse, dtype=dtype, rtol=rtol, atol=atol, max_steps=max_steps,
                     log_floor=log_floor, seed=seed, step_tol=step_tol)
        pred = np.asarray(model.eval(model.params(**_public(prelim.params, model)),
                                     table.wi, table.wo))
        eps = _data_args(table, "log", fixed, log_floor, None, jnp.float64)[4]
        res = np.log(pred + np.asarray(eps)) - np.log(table.values + np.asarray(eps))
        mad = np.median(np.abs(res - np.median(res)))
        robust_scale = CAUCHY_EFFICIENCY * max(1.4826 * mad, 1e-12)
        init = _public(prelim.params, model)

    x64 = dtype == "float64"
    jdtype = jnp.float64 if x64 else jnp.float32
    with jax.enable_x64(x64):
        result = _fit_impl(table, model, loss, fixed, layout, solver, init, starts, coarse,
                           jdtype, rtol, atol, max_steps, log_floor, robust_scale, seed,
                           step_tol, refine_steps)
    result.diagnostics["wall_time_s"] = time.perf_counter() - t_start
    if not result.diagnostics["converged"]:
        message = f"fit did not converge: {result.diagnostics['message']}"
        if strict:
            raise RuntimeError(message)
        warnings.warn(message, ConvergenceWarning, stacklevel=2)
    return result


def _public(params, model):
    """The keyword arguments of :meth:`Model.params` from a result's parameter dict."""
    names = model.param_names + model.optional_param_names
    return {k: np.asarray(v) for k, v in params.items() if k in names}


#: optimistix result codes meaning "stopped at the step cap" (not a failure in itself).
_MAX_STEPS_CODES = tuple(
    int(optx.RESULTS._name_to_item[name]._value)
    for name in ("max_steps_reached", "nonlinear_max_steps_reached")
)

_NONFINITE_CODE = int(optx.RESULTS._name_to_item["nonfinite"]._value)

#: A fit from a user's ``init`` is a local minimum when a grid start's objective is below this
#: fraction of the solution's (on the grid's subsample; a factor 2 is far outside the noise of
#: a 512-sample objective, and far inside the factor 365 of the case found by the stress).
LOCAL_MINIMUM_RATIO = 0.5

#: Steps of ``"lm"`` unrolled before its while loop (see :func:`_lm_impl`).
LM_UNROLL = 2

#: Initial damping of ``"lm"`` in the refine on the whole table.
REFINE_DAMPING = 1e-8

#: Steps a further start (after the best grid start) gets before it is compared with the best.
PROBE_STEPS = 16

#: Floor of Marquardt's diagonal scaling in ``"lm"``, relative to the largest diagonal entry of
#: ``J^T J``. Near a bound the transform's derivative vanishes, and without a floor that
#: entry is undamped: measured on gold's red F0 = 1 (tests/test_fit.py), floors of 1e-12 /
#: 1e-6 / 1e-3 / 1e-2 / 1e-1 took 560 (not converged) / 49 / 39 / 34 / 45 steps.
DAMPING_FLOOR = 1e-2

#: Solver steps between two convergence checks.
CHUNK_STEPS = 48


def _chunked_solve(static, tol, z0, args, table, layout, step_tol, max_steps):
    """Run the solver in chunks of ``CHUNK_STEPS``, stopping at the first chunk after which
    the statistical convergence check holds (or the solver converges by its own criterion).

    This stops a solver that crawls towards a parameter on a bound (where the transform's
    derivative vanishes and convergence is only linear) as soon as the free parameters have
    converged, instead of after ``max_steps``.
    """
    chunk = dict(static, max_steps=min(CHUNK_STEPS, max_steps))
    total = 0
    z = z0
    while True:
        out = _compile.call(_solve, chunk, *tol, z, args)
        total += int(out[2])
        code = int(out[1])
        if code == 0 or total >= max_steps:
            break
        if code not in _MAX_STEPS_CODES:  # a failure other than the step cap
            break
        if _assess(out, table, layout, step_tol, allow_max_steps=True)["converged"]:
            break
        z = out[0]
    return out, total


def _assess(out, table, layout, step_tol, allow_max_steps=False):
    """Covariance and the convergence check of a solver output (outside jit, float64)."""
    resolution = _resolution(np.asarray(out[0]).dtype)
    z, code, n_steps, jtj, g, rss = (np.asarray(x, dtype=np.float64) if i != 1 else int(x)
                                     for i, x in enumerate(out))
    n_res = table.n_samples * table.n_channels
    dof = max(n_res - layout.size, 1)
    absolute = table.sigma is not None
    # Entries on a bound (dp/dz = 0 there) are held at it: the Laplace approximation says
    # nothing about them, and the others' covariance is conditional on them.
    bound = np.array([bool(at_bound(name, zi)) for name, zi in zip(layout.entry_names, z)])
    keep = ~bound
    jtj_inv = np.full_like(jtj, np.nan)
    try:
        sub = np.linalg.inv(jtj[np.ix_(keep, keep)])
        ok_inv = bool(np.all(np.isfinite(sub))) and bool(np.any(keep))
        jtj_inv[np.ix_(keep, keep)] = sub
    except np.linalg.LinAlgError:
        ok_inv = False
    # Scaled residuals r_s = r / sqrt(n_res): J^T J = n_res J_s^T J_s and rss = n_res rss_s.
    cov_z = jtj_inv / n_res if absolute else jtj_inv * rss / dof
    step = np.zeros_like(g)
    if ok_inv:
        step[keep] = -jtj_inv[np.ix_(keep, keep)] @ g[keep]
    else:
        step[:] = np.nan
    with np.errstate(invalid="ignore"):
        sd_z = np.sqrt(np.clip(np.diag(cov_z), 0, None))
        step_in_sd = np.where(keep, np.abs(step) / np.maximum(sd_z, 1e-300), 0.0)
    tiny = (np.abs(step) <= resolution * (1.0 + np.abs(z))) | bound
    step_ok = bool(np.all((step_in_sd < step_tol) | tiny))
    solver_ok = code == 0 or (allow_max_steps and code in _MAX_STEPS_CODES)
    converged = bool(solver_ok and ok_inv and step_ok and np.isfinite(rss))
    if not solver_ok:
        message = optx.RESULTS._index_to_message[code] or f"solver result {code}"
    elif not ok_inv:
        message = "J^T J is singular at the solution (a parameter is not constrained by the data)"
    elif not step_ok:
        worst = int(np.argmax(np.where(tiny, 0, step_in_sd)))
        message = (
            f"the solver stopped, but a Gauss-Newton step would still move "
            f"{layout.labels[worst]} by {step_in_sd[worst]:.3g} standard errors"
        )
    else:
        message = "converged"
    return dict(z=z, code=code, n_steps=n_steps, rss=rss, cov_z=cov_z, converged=converged,
                message=message, tiny=tiny, step_in_sd=step_in_sd, absolute=absolute,
                at_bound=[label for label, b in zip(layout.labels, bound) if b])


def _fit_impl(table, model, loss, fixed, layout, solver, init, starts, coarse, jdtype, rtol,
              atol, max_steps, log_floor, cauchy_c, seed, step_tol, refine_steps):
    diagnostics = {"solver": solver, "loss": loss, "dtype": np.dtype(jdtype).name,
                   "n_free": layout.size}
    compile_before = _compile.COMPILE_STATS["seconds"]
    use_coarse = coarse is not None and table.n_samples > coarse
    stage_table = _subsample(table, coarse, seed) if use_coarse else table

    # Starting points: data-driven grid (or the user's init), best `starts` of them.
    # The data-driven grid (also with a user's init: it is the local-minimum check below).
    grid_table = _subsample(stage_table, 512, seed + 1)
    grid_args = _data_args(grid_table, loss, fixed, log_floor, cauchy_c, jdtype)
    rough = _stack_candidates(model, fixed, jdtype)
    zs, objs = _compile.call(_grid_starts_jit, dict(model=model, layout=layout, loss=loss),
                     rough, grid_args)
    objs = np.nan_to_num(np.asarray(objs), nan=np.inf)
    if init is not None:
        init = dict(init)
        for name in layout.names:
            if name not in init:
                raise ValueError(f"init is missing {name!r} (free parameters: {layout.names})")
        candidates = [np.asarray(layout.pack(init))]
    else:
        # The best `starts` distinct minima of the grid (one per basin).
        minima = _grid_minima(model, objs)
        diagnostics["grid_minima"] = len(minima)
        candidates = [np.asarray(zs[i]) for i in minima[: max(1, starts)]]

    args = _data_args(stage_table, loss, fixed, log_floor, cauchy_c, jdtype)
    static = dict(model=model, layout=layout, loss=loss, solver=solver, max_steps=max_steps,
                  step_tol=float(step_tol), absolute=table.sigma is not None)
    tol = (jnp.asarray(rtol, jdtype), jnp.asarray(atol, jdtype))
    runs = []
    for i, cand in enumerate(candidates):
        z0 = jnp.asarray(cand, jdtype)
        if i == 0:
            out, n = _chunked_solve(static, tol, z0, args, stage_table, layout, step_tol,
                                    max_steps)
            runs.append((float(out[5]), out, n, False))
            continue
        # Further starts get a short probe first: one still worse than the best converged
        # start after it is abandoned (a start crawling along a bound towards a local
        # minimum would otherwise take hundreds of steps).
        probe = min(PROBE_STEPS, max_steps)
        out = _compile.call(_solve, dict(static, max_steps=probe), *tol, z0, args)
        n = int(out[2])
        best_obj = min(obj for obj, *_ in runs)
        worse = not (float(out[5]) < best_obj)
        if int(out[1]) != 0 and not worse and n < max_steps:
            out, more = _chunked_solve(static, tol, out[0], args, stage_table, layout,
                                       step_tol, max_steps - n)
            n += more
        runs.append((float(out[5]), out, n, int(out[1]) != 0 and worse))
    runs.sort(key=lambda item: item[0] if np.isfinite(item[0]) else np.inf)
    best = runs[0][1]
    diagnostics["starts"] = [
        {"objective": float(obj), "steps": int(n), "result": int(o[1]), "abandoned": ab}
        for obj, o, n, ab in runs
    ]
    steps = sum(int(n) for _, _, n, _ in runs)
    if use_coarse:
        # Refine on the whole table: a few Gauss-Newton steps from the coarse solution,
        # which is already within its (larger) statistical error of the answer; the full
        # solver runs only if the convergence check is not met after them.
        args = _data_args(table, loss, fixed, log_floor, cauchy_c, jdtype)
        t0 = time.perf_counter()
        if solver == "lm":  # stops as soon as the Gauss-Newton step is negligible
            # Nearly undamped: the coarse solution is already in the quadratic region.
            best = _compile.call(_solve, dict(static, damping=REFINE_DAMPING), *tol, best[0], args)
        else:
            refine = dict(static, solver="gauss-newton", max_steps=refine_steps)
            best = _compile.call(_solve, refine, *tol, best[0], args)
        steps += int(best[2])
        if not _assess(best, table, layout, step_tol, allow_max_steps=True)["converged"]:
            best, n = _chunked_solve(static, tol, best[0], args, table, layout, step_tol,
                                     max_steps)
            steps += n
        jax.block_until_ready(best)
        diagnostics["refine_s"] = time.perf_counter() - t0
    diagnostics["coarse_to_fine"] = bool(use_coarse)
    compile_s = _compile.COMPILE_STATS["seconds"] - compile_before
    check = _assess(best, table, layout, step_tol, allow_max_steps=True)
    z, code, n_steps, rss = check["z"], check["code"], check["n_steps"], check["rss"]
    cov_z, converged, message = check["cov_z"], check["converged"], check["message"]
    tiny, step_in_sd, absolute = check["tiny"], check["step_in_sd"], check["absolute"]
    diagnostics["at_bound"] = check["at_bound"]
    if converged and init is not None:
        # A local minimum: from a user's start the solver converges to whatever minimum is
        # nearest. A grid start that is already much better than the solution (on the
        # grid's subsample) proves that a better minimum exists.
        solution = float(_compile.call(_objective, dict(model=model, layout=layout, loss=loss),
                               jnp.asarray(z, jdtype), grid_args))
        if objs.min() < LOCAL_MINIMUM_RATIO * solution:
            converged = False
            best_grid = layout.unpack(jnp.asarray(zs[int(np.argmin(objs))]), fixed)
            where = ", ".join(f"{k}={float(np.asarray(best_grid[k]).ravel()[0]):.4g}"
                              for k in ("alpha", "alpha_x") if k in best_grid)
            message = (
                f"a local minimum: the data-driven grid start ({where}) already has "
                f"{solution / objs.min():.3g}x lower objective than the solution reached "
                f"from init; fit without init (or with it as one of several starts)"
            )

    # Delta method to the constrained parameters.
    dpdz = np.asarray(layout.jacobian_diag(jnp.asarray(z)))
    cov = cov_z * np.outer(dpdz, dpdz)
    diagnostics.update(
        converged=converged,
        message=message,
        solver_result=int(code),
        steps=int(steps),
        final_steps=int(n_steps),
        objective=float(rss),
        residual_rms=float(math.sqrt(rss)),
        n_samples=table.n_samples,
        n_channels=table.n_channels,
        gauss_newton_step_in_stderr=float(np.max(np.where(tiny, 0, step_in_sd))),
        covariance="absolute (sigma given)" if absolute else "scaled by the residual variance",
        robust_scale=None if cauchy_c is None else float(cauchy_c),
        compile_time_s=float(compile_s),
    )
    return FitResult.build(model, layout, z, cov, fixed, table, diagnostics)
