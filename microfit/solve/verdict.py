"""The verdict on a least-squares solution, written once and batched over a leading axis.

Every entry point (``fit``, ``fit_batch`` on either engine, ``fit_texels`` / ``fit-maps``,
``compare``) judges its solutions by these rules:

Entries on a bound
    An entry whose transform sits on its bound (``dp/dz = 0`` there) is held at it: the
    Laplace approximation says nothing about it and the others' covariance is conditional
    on it.

Identifiability
    ``J^T J`` of the free entries is equilibrated to unit diagonal
    (``C = D^-1/2 J^T J D^-1/2``, invariant to the parameters' units) and its eigenvalues
    taken. The numerical rank counts those above :data:`RANK_RTOL` (float64;
    :data:`RANK_RTOL_F32` for float32 solutions) times the largest; ``condition`` is the ratio
    of the largest to the smallest. Fewer residuals than free entries, a rank below their
    number, or (without a known sigma) no residual degree of freedom: not identified, and
    the variance of every entry involved is infinite (never a tiny number).

Effective degrees of freedom under the log floor
    A floored residual ``log(f + eps) - log(y + eps)`` of a row far below ``eps`` is zero
    whatever the noise; each residual counts by ``w = y / (y + eps)`` (:func:`floor_weights`)
    and ``dof = sum(w^2) - P`` (:func:`effective_dof`).

Covariance and the delta method
    ``(J^T J)^{-1} / n_res`` with a known sigma, else ``(J^T J)^{-1} rss / dof``; the
    constrained parameters' covariance by the delta method (:func:`delta_covariance`).

Convergence
    The remaining Gauss-Newton step must be below ``step_tol`` standard errors in every
    entry not on a bound, or negligible (:func:`step_rule`); float32 solutions against
    ``max(step_tol, FLOAT32_STEP_TOL)``. The same rule is evaluated inside the solvers (in
    JAX: ``xp=jax.numpy``) as their stopping test.

References
----------
D. A. Belsley, E. Kuh, R. E. Welsch, "Regression Diagnostics", Wiley 1980 (scaled condition
numbers, collinearity).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .constants import MAX_STEPS_CODES, SUCCESS, resolution

__all__ = ["RANK_RTOL", "RANK_RTOL_F32", "ILL_CONDITION", "FLOAT32_STEP_TOL", "COMPONENT_MIN",
           "floor_weights", "effective_dof", "step_rule", "delta_covariance", "Verdict",
           "judge", "step_tolerance", "keep_eig", "take", "max_vif"]

#: Relative eigenvalue of the equilibrated ``J^T J`` below which a direction is not
#: determined by the data (float64 solutions: rounding leaves ~1e-16).
RANK_RTOL = 1e-10
#: The same for float32 solutions (``J^T J`` summed in float32: rounding leaves ~1e-7).
RANK_RTOL_F32 = 1e-5
#: Condition of the equilibrated ``J^T J`` above which a fit warns.
ILL_CONDITION = 1e6
#: The convergence rule's step tolerance (standard errors) for float32 solutions: a float32
#: residual's coherent rounding keeps a solve ~0.0125 SE from its float64 optimum on the
#: gold example (N = 1,950 x 3).
FLOAT32_STEP_TOL = 0.05
#: Eigenvector components below this do not make an entry part of an undetermined
#: combination.
COMPONENT_MIN = 0.1


def floor_weights(y, eps, xp=np):
    """``w = y / (y + eps)`` per sample and channel (``eps`` broadcast against ``y``):
    the factor by which the log floor compresses a residual (1 above it, 0 far below)."""
    y = xp.clip(y, 0.0, None)
    return y / (y + eps)


def effective_dof(weights, n_free, axis=None):
    """``sum(w^2) - n_free``: the residuals that carry noise less the free entries."""
    return (weights * weights).sum(axis=axis) - n_free


def step_tolerance(step_tol, dtype):
    """The convergence rule's tolerance for a solution of ``dtype``."""
    return max(step_tol, FLOAT32_STEP_TOL) if np.dtype(dtype) == np.float32 else step_tol


def step_rule(step, sd, z, bound, tol, dtype, xp=np):
    """The convergence rule: ``(ok, step_in_sd, tiny)`` over the last axis.

    ``step`` is the remaining Gauss-Newton step, ``sd`` the entries' standard errors, ``z``
    the solution (in the same variables), ``bound`` the entries held on a bound. ``ok``
    where every entry's step is below ``tol`` standard errors or negligible (at most
    :func:`~.constants.resolution` relative) and the step is finite.
    """
    keep = ~bound
    step_in_sd = xp.where(keep, xp.abs(step) / xp.maximum(sd, 1e-300), 0.0)
    tiny = (xp.abs(step) <= resolution(dtype) * (1.0 + xp.abs(z))) | bound
    ok = xp.all((step_in_sd < tol) | tiny, axis=-1) & xp.all(xp.isfinite(step) | bound, axis=-1)
    return ok, step_in_sd, tiny


def delta_covariance(cov_z, dpdz):
    """The covariance of the constrained parameters from that of ``z`` (delta method; the
    transforms act element-wise, so ``J = diag(dp/dz)``), over any leading axes. An
    undetermined entry (infinite variance) stays undetermined whatever its slope."""
    cov_z = np.asarray(cov_z, np.float64)
    dpdz = np.asarray(dpdz, np.float64)
    with np.errstate(invalid="ignore"):
        cov = cov_z * dpdz[..., :, None] * dpdz[..., None, :]
    inf = np.isinf(np.diagonal(cov_z, axis1=-2, axis2=-1))
    idx = np.arange(cov.shape[-1])
    diag = cov[..., idx, idx]
    cov[..., idx, idx] = np.where(inf, np.inf, diag)
    return cov


class Verdict(NamedTuple):
    """:func:`judge` of ``T`` solutions (leading axis: solutions; numpy, float64)."""

    converged: np.ndarray
    """(T,) solver stopped well, identified, covariance finite, step rule holds, rss finite
    (lack of fit is judged on top, :mod:`.lackfit`)."""
    solver_ok: np.ndarray
    identified: np.ndarray
    ok_inv: np.ndarray
    step_ok: np.ndarray
    finite: np.ndarray
    """(T,) ``J^T J`` finite."""
    bound: np.ndarray
    """(T, P) entries held on a bound."""
    n_keep: np.ndarray
    n_effective: np.ndarray
    dof: np.ndarray
    rank: np.ndarray
    condition: np.ndarray
    lam: np.ndarray
    """(T, P) eigenvalues of the equilibrated ``J^T J`` (an entry on a bound: 1)."""
    vec: np.ndarray
    """(T, P, P) their eigenvectors (columns)."""
    small: np.ndarray
    """(T, P) eigenvalues below the rank tolerance (undetermined directions)."""
    involved: np.ndarray
    """(T, P) entries of an undetermined combination."""
    cov_z: np.ndarray
    """(T, P, P) Laplace covariance of ``z`` (NaN for entries on a bound, infinite variance
    for undetermined ones)."""
    step: np.ndarray
    step_in_sd: np.ndarray
    tiny: np.ndarray


def judge(z, jtj, g, rss, codes, bound, *, n_res, n_effective, absolute, step_tol,
          allow_max_steps=False):
    """The :class:`Verdict` of ``T`` solutions.

    ``z`` (T, P) unconstrained solutions (their dtype decides the float32 tolerances),
    ``jtj`` (T, P, P), ``g`` (T, P), ``rss`` (T,) of the residual scaled by
    ``1/sqrt(n_res)``; ``codes`` (T,) solver result codes; ``bound`` (T, P); ``n_res`` the
    residual count (samples x channels); ``n_effective`` (T,) ``sum(w^2)``
    (:func:`floor_weights`; ignored when ``absolute``); ``absolute`` whether the residuals are
    in units of a known sigma.
    """
    dtype = np.asarray(z).dtype
    float32 = dtype == np.float32
    z, jtj, g, rss = (np.asarray(x, np.float64) for x in (z, jtj, g, rss))
    t, p = z.shape
    bound = np.asarray(bound, bool)
    keep = ~bound
    n_keep = keep.sum(axis=1)
    n_eff = np.full(t, float(n_res)) if absolute else np.asarray(n_effective, np.float64)
    dof = n_eff - n_keep

    # Rank and condition of the equilibrated J^T J of the kept entries; a held entry gets an
    # identity row and column (eigenvalue 1, between the kept block's extremes: a
    # correlation matrix's eigenvalues average 1), so it changes neither.
    both = keep[:, :, None] & keep[:, None, :]
    eye = np.broadcast_to(np.eye(p), (t, p, p))
    a = np.where(both, jtj, eye)
    finite = np.all(np.isfinite(a), axis=(1, 2))
    a = np.where(finite[:, None, None], a, eye)
    diag = np.diagonal(a, axis1=1, axis2=2)
    dead = diag <= 0
    d = np.sqrt(np.where(dead, 1.0, diag))
    c = a / (d[:, :, None] * d[:, None, :])
    c = np.where(dead[:, :, None] | dead[:, None, :], 0.0, c)
    lam, vec = np.linalg.eigh(c)
    top = np.maximum(lam[:, -1], 0.0)
    rtol = RANK_RTOL_F32 if float32 else RANK_RTOL
    small = np.where(top[:, None] > 0, lam <= rtol * top[:, None], True)
    rank = np.where(finite, p - small.sum(axis=1) - (p - n_keep), 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        condition = np.where(small.any(axis=1) | (lam[:, 0] <= 0) | (n_keep == 0) | ~finite,
                             np.inf, lam[:, -1] / lam[:, 0])
    involved = np.any(small[:, None, :] & (np.abs(vec) >= COMPONENT_MIN), axis=2) & keep
    involved |= ~finite[:, None] & keep
    identified = (n_res >= n_keep) & (absolute | (dof > 0)) & (rank == n_keep) & finite

    # Covariance and the remaining Gauss-Newton step.
    inv = np.full((t, p, p), np.nan)
    ok = identified & (n_keep > 0)
    for k in np.flatnonzero(ok):  # (one by one: a singular matrix must not fail the others)
        try:
            inv[k] = np.linalg.inv(a[k])
        except np.linalg.LinAlgError:
            pass
    ok_inv = ok & np.all(np.isfinite(inv), axis=(1, 2))
    scale = np.full(t, 1.0 / n_res) if absolute else rss / np.where(dof > 0, dof, 1.0)
    with np.errstate(invalid="ignore"):
        cov_z = np.where(both & ok_inv[:, None, None], inv * scale[:, None, None], np.nan)
        step = -np.einsum("tij,tj->ti", np.where(both, np.nan_to_num(inv), 0.0),
                          np.where(keep, g, 0.0))
    step = np.where(ok_inv[:, None], step, np.nan)
    undetermined = np.where((rank < n_keep)[:, None], involved, keep) & ~ok_inv[:, None]
    idx = np.arange(p)
    cov_z[:, idx, idx] = np.where(undetermined, np.inf, cov_z[:, idx, idx])
    with np.errstate(invalid="ignore"):
        sd_z = np.sqrt(np.clip(np.diagonal(cov_z, axis1=1, axis2=2), 0, None))
    step_ok, step_in_sd, tiny = step_rule(step, sd_z, z, bound, step_tolerance(step_tol, dtype),
                                          dtype)
    step_ok &= ok_inv
    codes = np.asarray(codes)
    solver_ok = (codes == SUCCESS) | (allow_max_steps & np.isin(codes, MAX_STEPS_CODES))
    converged = solver_ok & identified & ok_inv & step_ok & np.isfinite(rss)
    return Verdict(converged=converged, solver_ok=solver_ok, identified=identified,
                   ok_inv=ok_inv, step_ok=step_ok, finite=finite, bound=bound, n_keep=n_keep,
                   n_effective=n_eff, dof=dof, rank=rank, condition=condition, lam=lam, vec=vec,
                   small=small & keep_eig(vec, keep), involved=involved, cov_z=cov_z,
                   step=step, step_in_sd=step_in_sd, tiny=tiny)


def keep_eig(vec, keep):
    """(T, P) whether each eigenvector lies on the kept entries (not a held entry's own)."""
    return np.sum(np.where(keep[:, :, None], vec * vec, 0.0), axis=1) > 0.5


def take(stack, rows):
    """Rows ``rows`` of every field of a NamedTuple of stacked arrays (or of dicts of them),
    as a NamedTuple of the same type (an integer ``rows`` drops the leading axis)."""
    def pick(x):
        if isinstance(x, dict):
            return {k: pick(v) for k, v in x.items()}
        return x if x is None else np.asarray(x)[rows]

    return type(stack)(*(pick(x) for x in stack))


def max_vif(v):
    """(T,) the largest variance inflation factor of each :class:`Verdict`'s equilibrated
    ``J^T J`` (``(C^-1)_ii = sum_k vec_ik^2 / lam_k``; 1 = orthogonal entries, infinite when a
    direction is undetermined; an entry on a bound counts 1). Belsley, Kuh and Welsch (1980)."""
    lam = np.asarray(v.lam, np.float64)
    inv = np.where(lam > 0, 1.0 / np.where(lam > 0, lam, 1.0), np.inf)
    vec2 = np.asarray(v.vec, np.float64) ** 2
    vif = np.sum(np.where(vec2 > 0, vec2 * inv[:, None, :], 0.0), axis=-1)
    return np.where(np.asarray(v.finite), np.max(vif, axis=-1), np.inf)
