"""The log loss, the residual every engine fits by default, written once.

``r = log(f + eps) - log(y + eps)``: the maximum-likelihood residual of multiplicative
log-normal noise ``y = f exp(e)`` (:mod:`microfit.fitting.losses` tabulates it with the other
losses); ``eps`` is the log floor (:data:`.constants.LOG_FLOOR` times the channel's peak). The
data's half, :func:`log_term`, is computed once per table (texel); :func:`log_residual` at every
evaluation of the model. ``xp`` is the array module (``jax.numpy`` or ``numpy``).
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["log_term", "log_residual"]


def log_term(y, eps, xp=jnp):
    """``log(y + eps)``: the data's half of the log residual."""
    return xp.log(y + eps)


def log_residual(f, term, eps, xp=jnp):
    """``log(f + eps) - term`` for the model values ``f`` and the :func:`log_term` ``term``."""
    return xp.log(f + eps) - term
