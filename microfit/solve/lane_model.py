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
    """Per channel: the values ``f_c`` (M,) and the derivative columns ``[df_c/dshared_i,
    df_c/dcolour_k]`` (lists of (M,) arrays)."""
    names = free_names(model).colour
    n_ch = colour[names[0]].shape[0]
    s = shared.shape[0]
    if model.multiscatter:  # not affine in the colours: the general linearisation
        f, jac = linearise(model, shared, colour, geo)
        return [(f[:, c], [jac[i, :, c] for i in range(s + len(names))]) for c in range(n_ch)]
    fn = partial(basis, model, geo=geo)
    tangents = jnp.eye(s, dtype=shared.dtype)
    b, db = jax.vmap(lambda t: jax.jvp(fn, (shared,), (t,)), out_axes=(None, 0))(tangents)
    out = []
    for c in range(n_ch):
        cv = [colour[n][c] for n in names]
        fc = b[0] + sum(v * b[k + 1] for k, v in enumerate(cv))
        cols = [db[i, 0] + sum(v * db[i, k + 1] for k, v in enumerate(cv)) for i in range(s)]
        out.append((fc, cols + [b[k + 1] for k in range(len(names))]))
    return out


def normal_terms(model, shared, colour, lane):
    """Residuals and arrow-structured normal equations of the log loss for one lane."""
    s = shared.shape[0]
    n_col = len(colour)
    rss = 0.0
    a = [[0.0] * s for _ in range(s)]
    bs, ds, gs, gcs = [], [], [0.0] * s, []
    for c, (fc, jac) in enumerate(_channel_columns(model, shared, colour, lane.geo)):
        inv = lane.weight[c] / (fc + lane.eps[c])  # d log(f + eps) / df, times the weight
        r = log_residual(fc, lane.y[c], lane.eps[c]) * lane.weight[c]
        cols = [d * inv for d in jac]
        rss = rss + jnp.sum(r * r)
        for i in range(s):
            gs[i] = gs[i] + jnp.sum(cols[i] * r)
            for j in range(i + 1):
                a[i][j] = a[i][j] + jnp.sum(cols[i] * cols[j])
        bs.append([[jnp.sum(cols[i] * cols[s + m]) for m in range(n_col)] for i in range(s)])
        ds.append([[jnp.sum(cols[s + i] * cols[s + j]) for j in range(n_col)]
                   for i in range(n_col)])
        gcs.append([jnp.sum(cols[s + m] * r) for m in range(n_col)])
    for i in range(s):
        for j in range(i + 1, s):
            a[i][j] = a[j][i]
    return rss, Normal(a, bs, ds, gs, gcs)


def residuals(model, shared, colour, lane):
    """The weighted log residuals ``(C, M)`` of one lane (those :func:`normal_terms` sums),
    for the lack-of-fit test (:mod:`microfit.solve.lackfit_batch`)."""
    f = model.traced_eval_geometry(to_params(model, shared, colour), lane.geo)
    return jnp.stack([log_residual(fc, lane.y[c], lane.eps[c]) * lane.weight[c]
                      for c, fc in enumerate(f)])
