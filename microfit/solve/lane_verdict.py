"""The verdict on one lane at its last accepted point: parameters, standard errors, masks.

The Laplace covariance ``s^2 (J^T J)^{-1}`` with ``s^2 = rss / dof``, the delta method to
``(alpha_x, alpha_y, rotation)``, the convergence rule every entry point shares
(:func:`microfit.solve.verdict.step_rule`), and identifiability from the variance inflation
factors of the equilibrated ``J^T J`` (Belsley, Kuh & Welsch 1980) and the standard errors.
A colour on its bound is held there (:func:`held_on_bound`, :func:`hold`): the step and the
covariance are conditional on it.
"""

from __future__ import annotations

import jax.numpy as jnp

from .arrow import Normal, newton
from .constants import wrap_rotation
from .lane_model import polar, residuals, to_params
from .lane_records import LaneData, TexelFit, free_names
from .verdict import step_rule, step_tolerance

__all__ = ["MAX_VIF", "MAX_LOG_ALPHA_SE", "MAX_COLOUR_SE", "MAX_ROTATION_SE", "held_on_bound",
           "hold", "gn_small", "lane_result"]

#: A texel is identifiable when every variance inflation factor of its equilibrated
#: ``J^T J`` is below this, every log-roughness variable has a standard error below
#: ``MAX_LOG_ALPHA_SE`` (alpha known within a factor of e) ...
MAX_VIF = 1e6
MAX_LOG_ALPHA_SE = 1.0

#: ... every colour parameter a standard error below this (half its range [0, 1]) ...
MAX_COLOUR_SE = 0.5

#: ... and the rotation (anisotropic models) a standard error below this (radians).
MAX_ROTATION_SE = 0.25


def held_on_bound(colour, nrm, names):
    """Per channel and colour parameter: held on its bound (at 0 or 1 with the gradient
    pointing out of [0, 1]), as the general engine holds an entry on its bound
    (:mod:`microfit.solve.verdict`): the step and the covariance are conditional on it."""
    n_ch = len(nrm.D)
    out = []
    for c in range(n_ch):
        row = []
        for m, n in enumerate(names):
            v, g = colour[n][c], nrm.gc[c][m]
            row.append(((v >= 1.0) & (g < 0)) | ((v <= 0.0) & (g > 0)))
        out.append(row)
    return out


def hold(nrm, held):
    """The normal equations with the ``held`` colour entries removed (unit diagonal, no
    coupling, zero gradient: their step is 0, the others' conditional on them)."""
    s = len(nrm.A)
    B, D, gc = [], [], []
    for c, (b, d, g) in enumerate(zip(nrm.B, nrm.D, nrm.gc)):
        h = held[c]
        k = len(d)
        B.append([[jnp.where(h[m], 0.0, b[i][m]) for m in range(k)] for i in range(s)])
        D.append([[jnp.where(h[i] | h[j], 1.0 if i == j else 0.0, d[i][j]) for j in range(k)]
                  for i in range(k)])
        gc.append([jnp.where(h[m], 0.0, g[m]) for m in range(k)])
    return Normal(nrm.A, B, D, nrm.gs, gc)


def gn_small(gn, s2, tol):
    """The convergence rule of every entry point (:func:`microfit.solve.verdict.step_rule`)
    on the undamped Gauss-Newton step (``gn``: :func:`~.arrow.newton` of the held normal
    equations; float32 lanes at :func:`~.verdict.step_tolerance`)."""
    step = jnp.stack(list(gn.step_s) + [d for dc in gn.step_c for d in dc])
    sd = jnp.sqrt(jnp.maximum(s2 * jnp.stack(list(gn.var_s) + [v for vc in gn.var_c for v in vc]),
                              0.0))
    ok, _, _ = step_rule(step, sd, jnp.zeros_like(step), jnp.zeros(step.shape, bool),
                         step_tolerance(tol, s2.dtype), s2.dtype, xp=jnp)
    return ok


def lane_result(state, dof_raw, data, geo, *, config):
    """The :class:`TexelFit` of one lane at its last accepted point, and its weighted log
    residuals ``(C, M)`` there (for the lack-of-fit test, judged on the host)."""
    out = _finish(config.model, state, jnp.maximum(dof_raw, 1.0), config.step_tol)
    r = residuals(config.model, state.shared, state.colour, LaneData(geo, *data))
    return out._replace(identifiable=out.identifiable & (dof_raw >= 1.0)), r


def _finish(model, state, dof, step_tol):
    """Parameters, standard errors and masks of a lane at its last accepted point."""
    names = free_names(model).colour
    held = held_on_bound(state.colour, state.nrm, names)
    nrm, rss = hold(state.nrm, held), state.rss
    n_ch = len(nrm.D)
    s2 = rss / dof
    gn = newton(nrm)
    var_s, var_c, shared_inv = gn.var_s, gn.var_c, gn.shared_inv
    converged = gn_small(gn, s2, step_tol) & jnp.isfinite(rss)
    # Variance inflation factors of the equilibrated matrix E N E (E = diag N^-1/2):
    # (E N E)^-1_ii = N_ii (N^-1)_ii.
    vifs = jnp.stack([v * nrm.A[i][i] for i, v in enumerate(var_s)]
                     + [v * d[i][i] for vc, d in zip(var_c, nrm.D) for i, v in enumerate(vc)])
    max_vif = jnp.max(jnp.where(jnp.isfinite(vifs) & (vifs > 0), vifs, jnp.inf))
    held_c = {n: jnp.stack([held[c][m] for c in range(n_ch)]) for m, n in enumerate(names)}
    se_c = {n: jnp.where(held_c[n], jnp.nan,
                         jnp.sqrt(s2 * jnp.stack([var_c[c][m] for c in range(n_ch)])))
            for m, n in enumerate(names)}
    params = to_params(model, state.shared, state.colour)
    stderr = dict(se_c)
    if model.anisotropic:
        # (ln alpha_x, ln alpha_y, rotation) from (m, u, v): the delta method with the
        # whole shared block of the covariance (u, v are correlated through the rotation).
        d, _ = polar(state.shared[1], state.shared[2])
        safe = jnp.where(d > 0, d, 1.0)
        c, s = state.shared[1] / safe, state.shared[2] / safe
        rows = ((1.0, c, s), (1.0, -c, -s), (0.0, -s / (2 * safe), c / (2 * safe)))
        var_t = [sum(r[i] * shared_inv[i][j] * r[j] for i in range(3) for j in range(3))
                 for r in rows]
        se_t = [jnp.sqrt(s2 * v) for v in var_t]
        se_log = jnp.stack(se_t[:2])
        stderr.update(alpha_x=params["alpha_x"] * se_t[0], alpha_y=params["alpha_y"] * se_t[1],
                      rotation=jnp.where(d > 0, se_t[2], jnp.inf))
        params["rotation"] = wrap_rotation(params["rotation"], jnp)
    else:
        se_log = jnp.sqrt(s2 * jnp.stack(var_s))
        stderr["alpha"] = params["alpha"] * se_log[0]
    identifiable = (max_vif < MAX_VIF) & jnp.all(se_log < MAX_LOG_ALPHA_SE)
    identifiable &= jnp.all(jnp.isfinite(se_log))
    for n, v in se_c.items():
        identifiable &= jnp.all((v < MAX_COLOUR_SE) | held_c[n])
    if model.anisotropic:  # a near-isotropic texel leaves the rotation undetermined
        identifiable &= stderr["rotation"] < MAX_ROTATION_SE
    return TexelFit(params=params, stderr=stderr, objective=rss, dof=dof, converged=converged,
                    identifiable=identifiable, max_vif=max_vif, steps=state.steps)
