"""``fit_texels``: the solver core's lane engine (:func:`microfit.solve.run_lanes`) through
microfit's executable cache."""

from __future__ import annotations

from ..cache import compiled
from ..solve import SolverConfig, run_lanes

__all__ = ["fit_texels"]


def fit_texels(y, wi, wo, weight=None, *, config=SolverConfig(), sharding=None, workers=None,
               lack_of_fit=None):
    """Fit ``config.model`` to every texel's samples at once (:func:`microfit.solve.run_lanes`
    with the executable cache; its parameters, ``lack_of_fit`` and its
    :class:`~microfit.solve.TexelFit`)."""
    return run_lanes(y, wi, wo, weight, config=config, sharding=sharding, workers=workers,
                     compiled=compiled, lack_of_fit=lack_of_fit)
