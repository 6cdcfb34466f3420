"""Starting points of a fit: a data-driven roughness grid with closed-form colours.

Every grid candidate fixes the roughness (anisotropic: also stretched and rotated); its
colour parameters are the closed-form linear least-squares solution (:func:`colour_init`),
and its objective is evaluated on a subsample of :data:`GRID_ROWS` rows. The distinct local
minima of the grid objective (:func:`grid_minima`) are the starts of the multi-start.
:func:`best_start` is the procedure of :func:`microfit.fit` in one call (the benchmarks
start scipy from it).
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .. import fresnel as _fresnel
from ..model import Model
from ..solve.constants import START_ALPHAS
from .. import cache
from ._layout import layout_for
from ._problem import (BATCH_AXES, COARSE_SIZE, prepare, prepare_stacked, subsample,
                       subsample_rows)
from ._residual import model_values, residual

__all__ = ["GRID_ALPHAS", "GRID_ROWS", "GRID_SEED_OFFSET", "BATCH_GRID_ROWS",
           "BATCH_GRID_SEED", "grid_shapes", "roughness_candidates", "stack_candidates",
           "grid_minima", "colour_init", "grid_starts", "grid_starts_jit", "grid_table",
           "best_start", "grid_starts_stacked", "grid_problem_stacked", "best_starts_stacked"]

#: Roughness values of the grid (anisotropic candidates are also stretched and rotated,
#: :func:`grid_shapes`).
GRID_ALPHAS = START_ALPHAS

#: Rows of the subsample on which the grid objective is evaluated.
GRID_ROWS = 512

#: The grid's subsample is drawn with the fit's ``seed`` plus this offset (the coarse
#: stage's subsample uses ``seed`` itself).
GRID_SEED_OFFSET = 1

#: Rows per table of the grid of a batch fit (the same rows of every table), and their seed.
BATCH_GRID_ROWS = 256
BATCH_GRID_SEED = 1


def grid_table(stage_table, seed):
    """The rows of ``stage_table`` on which the grid objective is evaluated."""
    return subsample(stage_table, GRID_ROWS, seed + GRID_SEED_OFFSET)


def grid_shapes(model):
    """``(alpha index, shape)`` of every grid candidate, in the order of the grid.

    The shape is ``(ratio, rotation)`` of an anisotropic candidate (``None`` isotropic).
    """
    shapes = [None]
    if model.anisotropic:
        shapes = [(1.0, 0.0)] + [(ratio, rot) for ratio in (2.5, 1 / 2.5)
                                 for rot in (0.0, math.pi / 4, -math.pi / 4)]
    return [(i, shape) for i in range(len(GRID_ALPHAS)) for shape in shapes]


def roughness_candidates(model, fixed):
    """A grid of starting roughness values (anisotropic: also stretched and rotated)."""
    out = []
    for i, shape in grid_shapes(model):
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


def stack_candidates(model, fixed, dtype, diffuse_on=True):
    """:func:`roughness_candidates` as ``{name: (K,) numpy array of dtype}`` (cached: a
    fit's fixed cost).

    A model with a free diffuse albedo also gets ``"diffuse_on"`` (1, or 0 with
    ``diffuse_on=False``: the albedo held at 0, so that the grid of the model without the
    lobe runs this model's program; :mod:`._family`).
    """
    key = (model, tuple((k, np.asarray(v).tobytes()) for k, v in sorted(fixed.items())),
           np.dtype(dtype).name, bool(diffuse_on))
    stacked = _CANDIDATES.get(key)
    if stacked is None:
        cands = roughness_candidates(model, fixed)
        stacked = {k: np.asarray([c[k] for c in cands], np.dtype(dtype)) for k in cands[0]}
        if model.diffuse and "diffuse_albedo" not in fixed:
            stacked["diffuse_on"] = np.full(len(cands), float(diffuse_on), np.dtype(dtype))
        for v in stacked.values():
            v.setflags(write=False)
        _CANDIDATES[key] = stacked
    return stacked


#: :func:`stack_candidates` per (model, fixed values, dtype, diffuse_on).
_CANDIDATES = {}


def grid_minima(model, objs):
    """Indices of the local minima of the grid objective, best first.

    Two candidates are neighbours when their roughness is one grid step apart (or equal) and
    they have the same shape, or one of them is isotropic; a candidate is a local minimum
    when no neighbour is better (ties broken by the order of the grid). Neighbouring
    candidates lie in one basin of the objective, so only the distinct minima are worth a
    start of their own.
    """
    cells = grid_shapes(model)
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


def colour_init(model, rough, fixed, geo, y, rows=1.0):
    """Closed-form colour parameters for one roughness candidate (relative linear LS).

    With Schlick Fresnel the BRDF is linear in F0 and in the diffuse albedo:
    ``f = B0 + F0 B1 + rho / pi``; ``B0`` and ``B1`` come from evaluating the model itself at
    F0 = 0 and 1, so no formula is repeated here. Residuals are weighted by ``1/y`` (close
    to the log loss), and by ``rows`` (0 on padding rows). Conductor and dielectric starts
    are mapped from that F0. Pure JAX: vmapped over candidates (and tables, in batch fits).
    A free albedo whose candidate has ``diffuse_on`` 0 (:func:`stack_candidates`) is held
    at 0 and F0 solved alone, as for the model without the lobe.
    """
    c_count = len(y)
    schlick = Model(ndf=model.ndf, anisotropic=model.anisotropic, masking=model.masking,
                    fresnel="schlick", roughness_convention=model.roughness_convention)
    dtype = y[0].dtype
    base = {k: rough[k] for k in (("alpha_x", "alpha_y", "rotation") if model.anisotropic
                                  else ("alpha",))}
    if model.fresnel == "schlick" and "f90" in fixed:
        base["f90"] = fixed["f90"]
    b0 = model_values(schlick, dict(base, f0=jnp.zeros(c_count, dtype)), geo)
    b1 = model_values(schlick, dict(base, f0=jnp.ones(c_count, dtype)), geo)
    fit_f0 = not (model.fresnel == "schlick" and "f0" in fixed)
    fit_rho = model.diffuse and "diffuse_albedo" not in fixed
    on = rough["diffuse_on"] > 0 if fit_rho else None  # (0: the albedo held at 0)
    f0s, rhos = [], []
    for c in range(c_count):
        a1 = b1[c] - b0[c]
        w = rows / jnp.maximum(y[c], 1e-12 * jnp.max(y[c]))
        target = y[c] - b0[c]
        f0 = fixed["f0"][c] if not fit_f0 else None
        rho = (fixed["diffuse_albedo"][c] if (model.diffuse and not fit_rho)
               else jnp.zeros((), dtype))
        if f0 is not None:
            target = target - f0 * a1
        if model.diffuse and not fit_rho:
            target = target - rho / math.pi
        wa, wd, wt = w * a1, w / math.pi, w * target
        if fit_f0 and fit_rho:
            m11, m12, m22 = wa @ wa, wa @ wd, wd @ wd
            r1, r2 = wa @ wt, wd @ wt
            det = m11 * m22 - m12 * m12
            f0 = jnp.where(on, (m22 * r1 - m12 * r2) / det, r1 / m11)
            rho = (m11 * r2 - m12 * r1) / det
        elif fit_f0:
            f0 = (wa @ wt) / (wa @ wa)
        elif fit_rho:
            rho = (wd @ wt) / (wd @ wd)
        f0s.append(f0)
        rhos.append(rho)
    f0 = jnp.clip(jnp.nan_to_num(jnp.stack(f0s), nan=0.5), 0.02, 0.98)
    rho = jnp.clip(jnp.nan_to_num(jnp.stack(rhos), nan=0.1), 0.01, 0.95)
    if fit_rho:
        rho = jnp.where(on, rho, 0.0)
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


def grid_starts(rough, problem, *, model, layout, loss):
    """Unconstrained starts and their objectives for a stack of roughness candidates."""

    def one(r):
        params = dict(colour_init(model, r, problem.fixed, problem.geo, problem.y,
                                  problem.rows))
        params.update(problem.fixed)
        z = layout.pack(params)
        res = residual(model, layout, loss, z, problem)
        return z, sum(jnp.sum(rc * rc) for rc in res)

    return jax.vmap(one)(rough)


#: :func:`grid_starts`, jitted (call it through :func:`._compile.call`).
grid_starts_jit = jax.jit(grid_starts, static_argnames=("model", "layout", "loss"))


@partial(jax.jit, static_argnames=("model", "layout", "loss"))
def grid_starts_stacked(rough, problem, *, model, layout, loss):
    """:func:`grid_starts` of every table of a stacked problem (``(B, K, P)`` starts and
    ``(B, K)`` objectives; call it through :func:`._compile.call`)."""
    fn = partial(grid_starts, model=model, layout=layout, loss=loss)
    return jax.vmap(fn, in_axes=(None, BATCH_AXES))(rough, problem)


def grid_problem_stacked(tables, loss, fixed, log_floor, dtype, problem=None):
    """The stacked problem on which :func:`microfit.fit_batch` evaluates its grid: the same
    :data:`BATCH_GRID_ROWS` rows of every table (``problem``, the whole tables' stacked
    problem, when they have no more rows)."""
    rows = subsample_rows(tables[0].n_samples, BATCH_GRID_ROWS, BATCH_GRID_SEED)
    if rows is None:
        return problem if problem is not None else prepare_stacked(
            tables, loss, fixed, log_floor, None, dtype, pad=True)
    return prepare_stacked([subsample(t, BATCH_GRID_ROWS, BATCH_GRID_SEED, idx=rows)
                            for t in tables], loss, fixed, log_floor, None, dtype, pad=True)


def best_starts_stacked(tables, model, fixed=None, loss="log", *, log_floor=None):
    """The grid starts :func:`microfit.fit_batch` picks for each of ``tables`` (equal sizes),
    as constrained values (float64)."""
    fixed = dict(fixed or {})
    layout = layout_for(model, fixed, tables[0].n_channels)
    with jax.enable_x64(True):
        grid = grid_problem_stacked(tables, loss, fixed, log_floor, jnp.float64)
        rough = stack_candidates(model, fixed, jnp.float64)
        zs, objs = cache.call(grid_starts_stacked, dict(model=model, layout=layout,
                                                           loss=loss), rough, grid)
        best = np.argmin(np.nan_to_num(np.asarray(objs), nan=np.inf), axis=1)
        z = np.asarray(zs)[np.arange(len(tables)), best]
        out = []
        for zi in z:
            p = layout.unpack(jnp.asarray(zi), {})
            out.append({k: (np.asarray(v, float) if np.ndim(v) else float(v))
                        for k, v in p.items()})
    return out


def best_start(table, model, fixed=None, loss="log", *, coarse=COARSE_SIZE, seed=0,
               log_floor=None):
    """The best grid candidate of :func:`microfit.fit` for ``table``, as constrained values
    ``{name: float or array}`` of the free parameters (float64)."""
    fixed = dict(fixed or {})
    layout = layout_for(model, fixed, table.n_channels)
    with jax.enable_x64(True):
        stage = table if coarse is None else subsample(table, coarse, seed)
        problem = prepare(grid_table(stage, seed), loss, fixed, log_floor, None, jnp.float64,
                          pad=GRID_ROWS)
        rough = stack_candidates(model, fixed, jnp.float64)
        zs, objs = cache.call(grid_starts_jit, dict(model=model, layout=layout, loss=loss),
                                 rough, problem)
        best = layout.unpack(zs[int(np.nanargmin(np.asarray(objs)))], {})
    return {k: (np.asarray(v, float) if np.ndim(v) else float(v)) for k, v in best.items()}
