"""The assessment of a solve: covariance, the convergence check, the delta method.

Outside jit, in float64. The convergence check is independent of the solver's own flag: the
remaining Gauss-Newton step must be small against the standard errors (a solver that
rejects every step and reports success at its starting point is caught here).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from ..params import at_bound
from ._solver import MAX_STEPS_CODES, SUCCESS, message as solver_message
from ._solver.check import resolution

__all__ = ["Assessment", "assess", "delta_covariance"]


@dataclass
class Assessment:
    """Covariance and convergence of one solver output (:class:`~._solver.SolveOutput`)."""

    z: np.ndarray
    """The unconstrained solution (float64)."""
    code: int
    """The solver's result code."""
    n_steps: int
    """Solver steps of this output."""
    rss: float
    """The objective ``r^T r`` (scaled residual)."""
    cov_z: np.ndarray
    """Laplace covariance of ``z`` (NaN rows/columns for entries held on a bound)."""
    converged: bool
    message: str
    tiny: np.ndarray
    """Per entry: the remaining step is negligible (or the entry is on a bound)."""
    step_in_sd: np.ndarray
    """Per entry: the remaining Gauss-Newton step in standard errors."""
    absolute: bool
    """The covariance is absolute (sigma given), else scaled by the residual variance."""
    at_bound: list
    """Labels of the entries held on a bound."""

    @property
    def max_step_in_sd(self):
        """The largest remaining Gauss-Newton step (standard errors) of a non-tiny entry."""
        return float(np.max(np.where(self.tiny, 0, self.step_in_sd)))


def assess(out, table, layout, step_tol, allow_max_steps=False):
    """The :class:`Assessment` of solver output ``out`` on ``table``.

    ``step_tol`` is the largest remaining Gauss-Newton step (in standard errors) of a
    converged fit; ``allow_max_steps`` accepts a solver stopped at its step cap.
    """
    res = resolution(np.asarray(out.z).dtype)
    z, jtj, g, rss = (np.asarray(x, dtype=np.float64) for x in (out.z, out.jtj, out.g, out.rss))
    code, n_steps = int(out.code), int(out.steps)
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
    tiny = (np.abs(step) <= res * (1.0 + np.abs(z))) | bound
    step_ok = bool(np.all((step_in_sd < step_tol) | tiny))
    solver_ok = code == SUCCESS or (allow_max_steps and code in MAX_STEPS_CODES)
    converged = bool(solver_ok and ok_inv and step_ok and np.isfinite(rss))
    if not solver_ok:
        message = solver_message(code)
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
    return Assessment(z=z, code=code, n_steps=n_steps, rss=float(rss), cov_z=cov_z,
                      converged=converged, message=message, tiny=tiny, step_in_sd=step_in_sd,
                      absolute=absolute,
                      at_bound=[label for label, b in zip(layout.labels, bound) if b])


def delta_covariance(layout, z, cov_z):
    """The covariance of the constrained parameters from that of ``z`` (delta method: the
    transforms act element-wise, so ``J = diag(dp/dz)``)."""
    dpdz = np.asarray(layout.jacobian_diag(jnp.asarray(z)))
    return cov_z * np.outer(dpdz, dpdz)
