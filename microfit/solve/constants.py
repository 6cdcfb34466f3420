"""The numbers every solver of microfit shares: one log floor, one alpha floor per engine's
variables, one start grid, one rotation wrap, the result codes.

Each rule here was written in two to four places before (with two values of the grid and two
intervals of the rotation); every entry point (``fit``, ``fit_batch``, ``fit_texels`` /
``fit-maps``, ``compare``) now reads it from this module.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["LOG_FLOOR", "floor_eps", "START_ALPHAS", "LANE_ALPHAS", "LANE_ALPHA_MIN",
           "wrap_rotation", "SUCCESS", "MAX_STEPS_CODES", "NONFINITE", "resolution"]

#: The log floor relative to each table's (texel's) brightest sample per channel: the log
#: loss compares ``log(f + eps)`` with ``log(y + eps)``, ``eps = LOG_FLOOR * max(y)``.
LOG_FLOOR = 1e-6

#: The roughness values of the general engine's start grid (:mod:`microfit.fitting._init`):
#: 14 values log-spaced over [2e-3, 0.9].
START_ALPHAS = tuple(float(a) for a in np.geomspace(2e-3, 0.9, 14))

#: The roughness values of the lane engine's shared start grid (:mod:`microfit.solve.lanes`):
#: five points over the same span (each lane evaluates every candidate, so the lane grid is
#: short; a parabola along log alpha refines the best one).
LANE_ALPHAS = (0.01, 0.03, 0.08, 0.2, 0.5)

#: The lane engine's lower bound of every alpha (it solves in ``log alpha`` on
#: ``[log LANE_ALPHA_MIN, 0]``); the general engine's is the parameter's own (1e-4,
#: :data:`microfit.params.SPECS`). A table fitted on this bound is not converged on the
#: lane engine (``fit_batch(engine="auto")`` refits it with the general one).
LANE_ALPHA_MIN = 1e-3

#: Result codes (the values of ``optimistix.RESULTS``: one numbering for every solver).
SUCCESS = 0
#: "stopped at the step cap" (not a failure in itself): optimistix's ``max_steps_reached``
#: and ``nonlinear_max_steps_reached``.
MAX_STEPS_CODES = (1, 7)
#: optimistix's ``nonfinite``.
NONFINITE = 9


def floor_eps(peak, xp=np):
    """The log floor of channels whose brightest sample is ``peak`` (a channel without a
    positive sample gets ``LOG_FLOOR``; never below the smallest normal number, which
    XLA:CPU would flush to zero)."""
    peak = xp.asarray(peak)
    tiny = np.finfo(peak.dtype).tiny if np.issubdtype(peak.dtype, np.floating) else 0.0
    return xp.maximum(LOG_FLOOR * xp.where(peak > 0, peak, 1.0), tiny)


def wrap_rotation(rot, xp=np):
    """Rotation modulo pi into ``(-pi/2, pi/2]`` (the anisotropic NDF is symmetric under a
    half turn)."""
    return 0.5 * math.pi - xp.mod(0.5 * math.pi - rot, math.pi)


def resolution(dtype):
    """Relative size of a step too small to matter: ``1e-7``, or 16 ulps of ``dtype``
    (float32 cannot represent a point closer to the optimum than that)."""
    return max(1e-7, 16.0 * float(np.finfo(dtype).eps))
