"""The model on one lane: solver variables to parameters, the affine colour basis, the
normal equations of the log loss.

With Schlick's Fresnel and a Lambertian lobe the BRDF is affine in F0 and the albedo, with the
same basis in every channel (:func:`basis`): colour derivatives are the basis itself and only
the roughness variables need a ``jvp``; models with multiple scattering use the general
:func:`linearise`. :func:`normal_terms` accumulates ``J^T J`` in its arrow structure
(:class:`~.arrow.Normal`), after Gpufit's fixed-size normal equations (Przybylski et al. 2017).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from .arrow import Normal
from .lane_records import free_names
from .logloss import log_residual

__all__ = ["polar", "to_params", "basis", "linearise", "normal_terms", "residuals"]


def polar(u, v):
    """``d = |(u, v)|`` and ``phi = atan2(v, u) / 2`` (0 at the origin, finite derivatives)."""
    r2 = u * u + v * v
    ok = r2 > jnp.finfo(r2.dtype).tiny
    d = jnp.sqrt(jnp.where(ok, r2, 1.0))
    return jnp.where(ok, d, 0.0), jnp.where(ok, 0.5 * jnp.arctan2(v, jnp.where(ok, u, 1.0)), 0.0)


def to_params(model, shared, colour):
    """Model parameters from the solver variables of one lane."""
    if model.anisotropic:
        d, rot = polar(shared[1], shared[2])
        out = {"alpha_x": jnp.exp(shared[0] + d), "alpha_y": jnp.exp(shared[0] - d),
               "rotation": rot}
    else:
        out = {"alpha": jnp.exp(shared[0])}
    out.update(colour)
    return out


def _colour_settings(names, dtype):
    """Colour rows of the affine basis: all zero, then each colour parameter 1 alone."""
    k = len(names)
    return jnp.concatenate([jnp.zeros((1, k), dtype), jnp.eye(k, dtype=dtype)])


def basis(model, shared, geo):
    """The affine colour basis of one lane: ``(k + 1, M)`` single-channel values.

    With Schlick's Fresnel and a Lambertian lobe (no multiple scattering) each channel is
    ``f_c = b_0 + sum_k colour_kc b_k``, the same ``b`` in every channel; ``b_0`` is the
    model at zero colour and ``b_k`` its change when colour ``k`` is 1 (exact for an
    affine map; both from :meth:`microfit.Model.traced_eval_geometry`).
    """
    names = free_names(model).colour
    rows = _colour_settings(names, shared.dtype)

    def one(values):
        col = {n: values[i:i + 1] for i, n in enumerate(names)}
        return model.traced_eval_geometry(to_params(model, shared, col), geo)[0]

    v = jax.vmap(one)(rows)
    return jnp.concatenate([v[:1], v[1:] - v[:1]])


def linearise(model, shared, colour, geo):
    """BRDF values ``(M, C)`` and directional derivatives ``(s + k, M, C)`` of one lane.

    One derivative per shared variable, then one per colour parameter with the tangent 1 in
    every channel (channel ``c`` depends only on its own colour value, so that column holds
    ``df_c / dcolour_c`` of every channel at once). ``geo`` is :func:`microfit.model.geometry`.
    """
    s = shared.shape[0]
    names = free_names(model).colour

    def f(sh, col):
        return jnp.stack(model.traced_eval_geometry(to_params(model, sh, col), geo), axis=-1)

    zero_s = jnp.zeros_like(shared)
    zero_c = {n: jnp.zeros_like(v) for n, v in colour.items()}
    tan_sh = jnp.stack([zero_s.at[i].set(1.0) for i in range(s)] + [zero_s] * len(names))
    tan_col = {n: jnp.stack([zero_c[n]] * s + [jnp.ones_like(colour[n]) if m == n else zero_c[n]
                                                 for m in names]) for n in names}
    primal = f(shared, colour)
    jac = jax.vmap(lambda ts, tc: jax.jvp(f, (shared, colour), (ts, tc))[1])(tan_sh, tan_col)
    return primal, jac


def _channel_columns(model, shared, colour, geo):
    """The values ``f`` (C, M) and the derivative columns ``[df/dshared_i, df/dcolour_k]``
    (a list of (C, M) arrays: channel ``c``'s row of a colour column is ``df_c/dcolour_kc``),
    every channel in one array."""
    names = free_names(model).colour
    s = shared.shape[0]
    if model.multiscatter:  # not affine in the colours: the general linearisation
        f, jac = linearise(model, shared, colour, geo)
        return f.T, [jac[i].T for i in range(s + len(names))]
    fn = partial(basis, model, geo=geo)
    tangents = jnp.eye(s, dtype=shared.dtype)
    b, db = jax.vmap(lambda t: jax.jvp(fn, (shared,), (t,)), out_axes=(None, 0))(tangents)
    cv = [colour[n][:, None] for n in names]  # (C, 1) each
    f = b[0] + sum(v * b[k + 1] for k, v in enumerate(cv))
    cols = [db[i, 0] + sum(v * db[i, k + 1] for k, v in enumerate(cv)) for i in range(s)]
    n_ch = colour[names[0]].shape[0]
    return f, cols + [jnp.broadcast_to(b[k + 1], (n_ch,) + b.shape[1:])
                      for k in range(len(names))]


def normal_terms(model, shared, colour, lane):
    """Residuals and arrow-structured normal equations of the log loss for one lane (the
    per-channel sums over the samples of (C, M) arrays, one reduction per entry)."""
    s = shared.shape[0]
    n_col = len(colour)
    f, jac = _channel_columns(model, shared, colour, lane.geo)
    inv = lane.weight / (f + lane.eps[:, None])  # d log(f + eps) / df, times the weight
    r = log_residual(f, lane.y, lane.eps[:, None]) * lane.weight
    cols = [d * inv for d in jac]
    dot = lambda u, v: jnp.sum(u * v, axis=-1)  # noqa: E731  (C,)
    n_ch = f.shape[0]
    rss = jnp.sum(dot(r, r))
    gs = [jnp.sum(dot(cols[i], r)) for i in range(s)]
    a = [[None] * s for _ in range(s)]
    for i in range(s):
        for j in range(i + 1):
            a[i][j] = a[j][i] = jnp.sum(dot(cols[i], cols[j]))
    bm = [[dot(cols[i], cols[s + m]) for m in range(n_col)] for i in range(s)]
    dm = [[dot(cols[s + i], cols[s + j]) for j in range(n_col)] for i in range(n_col)]
    gm = [dot(cols[s + m], r) for m in range(n_col)]
    bs = [[[bm[i][m][c] for m in range(n_col)] for i in range(s)] for c in range(n_ch)]
    ds = [[[dm[i][j][c] for j in range(n_col)] for i in range(n_col)] for c in range(n_ch)]
    gcs = [[gm[m][c] for m in range(n_col)] for c in range(n_ch)]
    return rss, Normal(a, bs, ds, gs, gcs)


def residuals(model, shared, colour, lane):
    """The weighted log residuals ``(C, M)`` of one lane (those :func:`normal_terms` sums),
    for the lack-of-fit test (:mod:`microfit.solve.lackfit_batch`)."""
    f = model.traced_eval_geometry(to_params(model, shared, colour), lane.geo)
    return jnp.stack([log_residual(fc, lane.y[c], lane.eps[c]) * lane.weight[c]
                      for c, fc in enumerate(f)])
