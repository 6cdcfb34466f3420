"""The one Levenberg-Marquardt rule of every microfit solve: damping, acceptance, stopping.

Every entry point solves by this rule: :func:`microfit.fit`, :func:`microfit.fit_batch` and
``compare`` through the dense normal equations of :mod:`microfit.fitting._solver.lm` (a
host loop over row chunks or over a pool of tables), :func:`microfit.maps.fit_texels` and
``fit-maps`` through the arrow-structured ones of :mod:`.lanes` (a device loop over
lanes). The two differ only in their linear algebra (how ``J^T J`` is stored and solved) and
in where the loop runs; each step is damped (:func:`damping_scale`), accepted and its
damping updated (:func:`gain_update`, by one of two measured :class:`Schedule` s), and
stopped (:func:`stopped`) by the functions below, written once over any leading lane axis
(``xp``: ``numpy`` or ``jax.numpy``). The statistical test that ends a solve is the
verdict's (:func:`.verdict.step_rule`).

References
----------
K. Levenberg (1944); D. W. Marquardt, SIAM J. Appl. Math. 11, 1963 (the diagonal scaling);
K. Madsen, H. B. Nielsen, O. Tingleff, "Methods for Non-Linear Least Squares Problems", 2nd
ed., DTU 2004 (algorithm 3.16: the gain ratio and Nielsen's damping update).
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["DAMPING", "DAMPING_FLOOR", "RTOL", "ATOL", "damping_scale", "Schedule", "NIELSEN",
           "FIXED_FACTORS", "Gain", "gain_update", "stopped"]

#: Initial damping ``mu`` of a solve from a start that is not known to be close.
DAMPING = 1e-3

#: Floor of Marquardt's diagonal scaling, relative to the largest diagonal entry of
#: ``J^T J``: near a bound the transform's derivative vanishes, and without a floor that
#: entry is undamped (the measurement behind the value: benchmarks/results/fit_solver_notes.md).
DAMPING_FLOOR = 1e-2

#: Default tolerances: the relative reduction of ``r^T r`` and step below which a solve
#: stops, and the gradient ``J^T r`` below which it stops.
RTOL = 1e-8
ATOL = 1e-10


def damping_scale(diag, xp):
    """Marquardt's scaling of the damping, ``max(diag(J^T J), DAMPING_FLOOR * max diag)``
    (the last axis: one problem's entries); the damped matrix is ``J^T J + mu * diag(scale)``."""
    tiny = xp.asarray(xp.finfo(diag.dtype).tiny, diag.dtype)
    return xp.maximum(diag, DAMPING_FLOOR * xp.max(diag, axis=-1, initial=0.0)[..., None] + tiny)


class Schedule(NamedTuple):
    """How the damping follows the steps: after an accepted step ``mu`` is multiplied by
    ``shrink`` (``adaptive``: by ``max(shrink, 1 - (2 rho - 1)^3)``, Nielsen's function of
    the gain ratio ``rho``) and the growth factor reset to ``grow``; after a rejected one
    ``mu`` is multiplied by the growth factor, which is then multiplied by ``grow_rate``."""

    adaptive: bool
    shrink: float
    grow: float
    grow_rate: float


#: Nielsen's update (Madsen, Nielsen & Tingleff 2004, eq. 3.16): the dense solves of
#: :func:`microfit.fit`, :func:`microfit.fit_batch` and ``compare``.
NIELSEN = Schedule(adaptive=True, shrink=1.0 / 3.0, grow=2.0, grow_rate=2.0)

#: Marquardt's fixed factors (1963): the lanes of :func:`microfit.maps.fit_texels`. From
#: their grid start a sharp lobe's first Gauss-Newton steps overshoot and the problem is
#: ill-conditioned (roughness against F0), so the damping must fall fast once steps are
#: accepted: on bench_maps' 4,096 isotropic texels 96.3 % of the lanes stop within 7 passes
#: with these factors, 86.8 % with Nielsen's (which keeps ``mu`` at gain ratios of 0.3-0.7),
#: 98.0 % against 96.2 % within 6 anisotropic. The dense solves keep Nielsen's: the fixed
#: factors moved the bundled gold fit by 5.6e-3 of its standard errors (within its
#: convergence test, but not the same fit; benchmarks/results/engines.md, session 12).
FIXED_FACTORS = Schedule(adaptive=False, shrink=0.3, grow=8.0, grow_rate=1.0)


class Gain(NamedTuple):
    """A trial step judged (one value per lane)."""

    accept: object
    """Whether the step is taken (the first pass, which only evaluates the start, always)."""
    mu: object
    """The next damping."""
    nu: object
    """The next damping growth factor."""
    actual: object
    """The actual reduction of ``r^T r``."""


def gain_update(first, rss, rss_new, predicted, mu, nu, xp, schedule=NIELSEN):
    """Accept a step whose gain ratio ``actual / predicted`` reduction of ``r^T r`` is
    positive, and update the damping by ``schedule`` (``predicted = -(2 h.g + h^T J^T J h)``,
    the reduction of the linear model for the step ``h`` taken; the first pass keeps ``mu``)."""
    dtype = rss.dtype
    tiny = xp.asarray(xp.finfo(dtype).tiny, dtype)
    actual = rss - rss_new
    gain = actual / xp.maximum(predicted, tiny)
    accept = first | (xp.isfinite(rss_new) & (gain > 0))
    if schedule.adaptive:
        shrink = xp.maximum(schedule.shrink, 1.0 - (2.0 * gain - 1.0) ** 3)
    else:
        shrink = schedule.shrink
    mu_acc = xp.where(first, mu, mu * shrink)
    return Gain(accept, xp.where(accept, mu_acc, mu * nu).astype(dtype),
                xp.where(accept, schedule.grow, schedule.grow_rate * nu).astype(dtype), actual)


def stopped(first, gain, ok, predicted, rss, step, size, gradient, rtol, atol, xp):
    """Whether a solve stops after this pass: the statistical test ``ok`` holds at the
    accepted point (:func:`.verdict.step_rule`), or the relative reduction and the step are
    below ``rtol``, or the gradient's largest entry below ``atol``, or the step has vanished
    (``step``: largest entry of the step, ``size``: ``1 +`` largest entry of the point)."""
    small = (xp.abs(gain.actual) <= rtol * rss) & (predicted <= rtol * rss) & (
        step <= rtol * size)
    stalled = step <= 1e-15 * size
    gradient_small = gradient <= atol
    return xp.where(first, ok | gradient_small,
                    (gain.accept & (ok | small)) | gradient_small | stalled)
