"""The shapes and records of the lane engine (:mod:`microfit.solve.lanes`).

Its settings (:class:`SolverConfig`, one compiled program each), the names of its solver
variables (:func:`free_names`), its result (:class:`TexelFit`, the stacked record
:class:`~.stacked.StackedFit`), and the two records a lane carries through the step loop: its
data (:class:`LaneData`) and its Levenberg-Marquardt state (:class:`LaneState`; Levenberg
1944, Marquardt 1963).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax

from ..model import Model
from .arrow import Normal
from .stacked import StackedFit

__all__ = ["DEFAULT_STEPS", "SolverConfig", "free_names", "FreeNames", "TexelFit", "LaneData",
           "LaneState"]

#: Default step cap by ``(ndf, anisotropic)``: each lane runs until it converges or reaches
#: it (a fixed count of 7 left 2 of 256 issue-22 tables unconverged, 12 steps were needed;
#: Beckmann's exponential tail converges slower: 98 % in 14 steps isotropic, 83 % in 20
#: anisotropic). The lanes of a chunk run as long as its slowest: most chunks stop far
#: below the cap.
DEFAULT_STEPS = {("ggx", False): 30, ("ggx", True): 30, ("beckmann", False): 40,
                 ("beckmann", True): 40}


@dataclass(frozen=True)
class SolverConfig:
    """Static settings of :func:`fit_texels` (hashable: one compiled program each).

    Parameters
    ----------
    model : microfit.Model
        GGX or Beckmann, isotropic or anisotropic, Schlick Fresnel, with or without diffuse.
    steps : int, optional
        The step cap: each lane runs Levenberg-Marquardt steps until it converges or has
        taken this many; default ``DEFAULT_STEPS`` of the model kind (GGX 30, Beckmann 40).
    step_tol : float
        A lane has converged when its Gauss-Newton step is below ``step_tol`` standard errors
        in every variable.
    dtype : {"float32", "float64"}
    """

    model: Model = Model()
    steps: int | None = None
    step_tol: float = 0.01
    dtype: str = "float32"

    def __post_init__(self):
        m = self.model
        if m.fresnel != "schlick":
            raise ValueError(f"fit-maps supports fresnel='schlick' only, got {m.fresnel!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.steps is None:
            object.__setattr__(self, "steps", DEFAULT_STEPS[m.ndf, bool(m.anisotropic)])
        if int(self.steps) < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps!r}")


def free_names(model):
    """The names of the fitted variables of ``model``: :class:`FreeNames` ``(shared, colour)``.

    ``shared`` act on every channel: ``log_alpha`` (isotropic), or for anisotropic models
    ``log_alpha = (ln alpha_x + ln alpha_y) / 2`` and the anisotropy vector
    ``(aniso_u, aniso_v) = d (cos 2 phi, sin 2 phi)`` with ``d = ln(alpha_x / alpha_y) / 2``
    and ``phi`` the rotation (:func:`~.lane_model.to_params`). Unlike ``(alpha_x, alpha_y,
    rotation)`` these have no singularity at isotropy, where the rotation is undefined and
    Gauss-Newton crawls. Each ``colour`` entry has one value per channel, each acting on its
    own.
    """
    shared = ("log_alpha", "aniso_u", "aniso_v") if model.anisotropic else ("log_alpha",)
    colour = ("f0", "diffuse_albedo") if model.diffuse else ("f0",)
    return FreeNames(shared, colour)


class FreeNames(NamedTuple):
    """The fitted variables of a model on the lane engine (:func:`free_names`)."""

    shared: tuple
    """Acting on every channel (the roughness variables)."""
    colour: tuple
    """One value per channel each."""


#: The lane engine's result: the one stacked record (:class:`~.stacked.StackedFit`).
TexelFit = StackedFit


class LaneData(NamedTuple):
    """Data of one texel: ``geo = (wi, wo)``, the data ``y`` (C, M; 1 where dropped), the per-sample
    ``weight`` (C, M; 0 for dropped samples), the log floor ``eps`` (C,)."""

    geo: tuple
    y: jax.Array
    weight: jax.Array
    eps: jax.Array


class LaneState(NamedTuple):
    """Levenberg-Marquardt state of one lane between two passes (the one rule's,
    :mod:`microfit.solve.lm`): the accepted point (``shared``, ``colour``), its ``rss`` and
    normal equations ``nrm``, the damping ``mu`` and its growth factor ``nu``, ``done``, and
    the passes so far (the first only evaluates the start)."""

    shared: jax.Array
    colour: dict
    rss: jax.Array
    nrm: Normal
    mu: jax.Array
    nu: jax.Array
    done: jax.Array
    steps: jax.Array
