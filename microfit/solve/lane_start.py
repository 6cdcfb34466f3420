"""The start of one lane: a roughness grid shared by every lane, closed-form colours per
candidate, the best candidate refined by a parabola along log alpha; the lane's log data and
its effective degrees of freedom (samples under the log floor count by ``y / (y + eps)``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .arrow import Normal
from .constants import LANE_ALPHAS, floor_eps
from .lane_model import basis
from .lane_records import LaneData, LaneState, free_names
from .lm import DAMPING, FIXED_FACTORS

__all__ = ["ISOTROPIC_START", "grid_candidates", "start_lane"]

#: The "isotropic" anisotropic start: ``d = ln(alpha_x / alpha_y) / 2`` of this (not 0, where
#: the derivatives along the anisotropy vector vanish through the polar map).
ISOTROPIC_START = 0.02


def grid_candidates(model, dtype):
    """The shared grid start, shape ``(len(LANE_ALPHAS), s)``: near-isotropic for anisotropic
    models too (in the solver's variables the anisotropy grows from there without a
    singularity; a grid of shapes and rotations converged fewer lanes, 97 % against 99 %
    in 6 steps on bench_maps' anisotropic texels)."""
    extra = [ISOTROPIC_START, 0.0] if model.anisotropic else []
    return jnp.asarray([[math.log(a)] + extra for a in LANE_ALPHAS], dtype)


def _refine_scale(cands, objs, best):
    """Parabolic refinement of the best grid point along the roughness scale: through it and
    its two neighbours, a parabola in ``log alpha`` of ``log objective``; its vertex, kept
    within the neighbours, replaces the candidate's (mean) log alpha."""
    n = cands.shape[0]
    lo = jnp.clip(best - 1, 0, n - 3)
    x = cands[:, 0]
    xs = jax.lax.dynamic_slice_in_dim(x, lo, 3)
    o = jnp.log(jnp.maximum(jax.lax.dynamic_slice_in_dim(objs, lo, 3),
                            jnp.finfo(cands.dtype).tiny))
    d1 = (o[1] - o[0]) / (xs[1] - xs[0])
    d2 = (o[2] - o[1]) / (xs[2] - xs[1])
    curv = (d2 - d1) / (xs[2] - xs[0])
    vertex = 0.5 * (xs[0] + xs[1]) - d1 / jnp.where(curv > 0, 2.0 * curv, 1.0)
    vertex = jnp.where(curv > 0, vertex, x[best])  # no minimum inside: keep the best point
    return cands[best].at[0].set(jnp.clip(jnp.nan_to_num(vertex, nan=x[best]), xs[0], xs[2]))


def _colour_start(model, shared, lane, y, n_ch):
    """Closed-form colours for one roughness candidate, and their objective.

    The colours minimise the relative squared error ``sum w (y - f)^2 / y^2`` per channel
    (close to the log loss, and linear in the colours: the model is affine in them, see
    :func:`basis`), clipped to [0, 1]; the objective approximates the log loss there.
    """
    names = free_names(model).colour
    dtype = shared.dtype
    tiny = jnp.finfo(dtype).tiny
    b = basis(model, shared, lane.geo)
    colours = {n: [] for n in names}
    obj = 0.0
    for c in range(n_ch):
        yc = y[c]
        w = lane.weight[c] / jnp.maximum(yc, lane.eps[c]) ** 2
        t = yc - b[0]
        if len(names) == 1:
            sol = [jnp.sum(w * b[1] * t) / jnp.maximum(jnp.sum(w * b[1] ** 2), tiny)]
        else:
            m11, m22 = jnp.sum(w * b[1] ** 2), jnp.sum(w * b[2] ** 2)
            m12 = jnp.sum(w * b[1] * b[2])
            r1, r2 = jnp.sum(w * b[1] * t), jnp.sum(w * b[2] * t)
            det = jnp.maximum(m11 * m22 - m12 * m12, tiny)
            sol = [(m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det]
        sol = [jnp.clip(jnp.nan_to_num(v, nan=0.5), 0.0, 1.0) for v in sol]
        fc = b[0] + sum(v * bk for v, bk in zip(sol, b[1:]))
        # 2 (f - y) / (f + y): log(f / y) to third order, symmetric, and without a logarithm
        # (the relative error alone favours too-narrow lobes: it never exceeds 1 below y).
        r = 2.0 * (fc - yc) / (fc + yc + 2.0 * lane.eps[c])
        obj = obj + jnp.sum(lane.weight[c] * r * r)
        for n, v in zip(names, sol):
            colours[n].append(v)
    return {n: jnp.stack(v) for n, v in colours.items()}, obj


def _normal_terms_shape(shared, n_ch, n_col, dtype):
    """A zero :class:`Normal` of the right structure (the scan's first carry)."""
    z = jnp.zeros((), dtype)
    s = shared.shape[0]
    return Normal([[z] * s for _ in range(s)], [[[z] * n_col for _ in range(s)]] * n_ch,
                   [[[z] * n_col for _ in range(n_col)]] * n_ch, [z] * s,
                   [[z] * n_col] * n_ch)


def _lane(y, weight, geo):
    """The data and log floor of one texel (``y``, ``weight``: (C, M))."""
    peak = jnp.max(jnp.where(weight > 0, y, 0.0), axis=1)
    # (at least the smallest normal number: a texel whose samples all underflow must not
    # get a floor that XLA:CPU flushes to zero, and 0 / 0 in its degrees of freedom)
    eps = floor_eps(peak, jnp)
    ypos = jnp.where(weight > 0, jnp.maximum(y, 0.0), 1.0)
    return LaneData(geo, ypos, weight, eps), ypos


def _dof(model, lane, ypos):
    """Effective residual degrees of freedom: ``sum w^2 - p`` with ``w = y / (y + eps)``.

    A residual under the log floor is zero whatever the noise, so it counts by ``w``, as in
    :mod:`microfit.solve.verdict` (Beckmann's exponential tail at small alpha puts most
    random light/view pairs under the floor; counting them whole shrank every standard
    error, 67 % of z-scores within 2 instead of 95 %). May be below 1 (nothing left to
    estimate the noise from): :func:`~.lane_verdict.lane_result` then marks the texel
    unidentifiable.
    """
    n_free = len(free_names(model).shared) + len(free_names(model).colour) * lane.y.shape[0]
    w = jnp.where(lane.weight > 0, ypos / (ypos + lane.eps[:, None]), 0.0)
    return jnp.sum(w * w) - n_free


def start_lane(y, weight, geo, cands, *, config):
    """The start of one texel: its :class:`LaneState` at the refined grid point, its log data
    ``(y, weight, eps)`` and its raw effective degrees of freedom."""
    model = config.model
    dtype = y.dtype
    names = free_names(model).colour
    n_ch = y.shape[0]
    lane, ypos = _lane(y, weight, geo)
    # The shared grid: closed-form colours per candidate, the best candidate per lane,
    # refined along the roughness scale.
    _, objs = jax.vmap(lambda sh: _colour_start(model, sh, lane, ypos, n_ch))(cands)
    objs = jnp.nan_to_num(objs, nan=jnp.inf)
    shared0 = _refine_scale(cands, objs, jnp.argmin(objs))
    colour0, _ = _colour_start(model, shared0, lane, ypos, n_ch)
    zeros = jax.tree_util.tree_map(jnp.zeros_like,
                                   _normal_terms_shape(shared0, n_ch, len(names), dtype))
    state = LaneState(shared0, colour0, jnp.asarray(jnp.inf, dtype), zeros,
                      jnp.asarray(DAMPING, dtype), jnp.asarray(FIXED_FACTORS.grow, dtype),
                      jnp.asarray(False), jnp.asarray(0, jnp.int32))
    return state, (lane.y, lane.weight, lane.eps), _dof(model, lane, ypos)
