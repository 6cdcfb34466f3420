"""Compiled programs shared across model variants (configurations as data where that pays).

Inside :func:`shared_programs` (``microfit compare``) a fit runs the programs of a larger
configuration, its *family*, in which the variant is a linear slice of the family's
parameter vector ``z_family = E z + c``:

- a model without a diffuse lobe is the model with one whose albedo is held at 0 (the lobe
  adds ``rho / pi``, and ``rho = 0`` is reached exactly at the lower end of the bound
  transform, :mod:`microfit.params`): the BRDF and every other Jacobian column are the
  same;
- an isotropic model is the anisotropic one with ``alpha_x = alpha_y = alpha`` and the
  rotation held at 0 (the widths share one bound transform, so ``z_alpha`` enters both and
  its Jacobian column is the sum of theirs; Walter et al. 2007's isotropic D and Lambda are
  the anisotropic ones at equal widths, Heitz 2014, sec. 5).

The solver's normal equations are the family's projected on the host, ``E^T J^T J E`` and
``E^T J^T r``; the grid start is the family's grid at the variant's candidates (the
isotropic ones of an anisotropic grid). ``microfit compare``'s 8 default variants then
compile the programs of 2 configurations instead of 8, answers equal to rounding.

Only where several variants are fitted: a single fit keeps its own, smaller programs (an
isotropic GGX fit through its family's would pay 1.5x the compile and 1.4x the run time of
a chunk). The NDF as run-time data did not pay: one program with a switch over both NDFs
compiled as long as the two programs (``benchmarks/results/compile_notes.md``).

References: B. Walter et al., EGSR 2007; E. Heitz, "Understanding the Masking-Shadowing
Function in Microfacet-Based BRDFs", JCGT 3(2), 2014.
"""

from __future__ import annotations

import contextvars
from contextlib import contextmanager
from dataclasses import replace
from typing import NamedTuple

import numpy as np

from ..params import to_unconstrained
from ._init import grid_shapes
from ._layout import Layout, layout_for

__all__ = ["Family", "family_of", "shared_programs"]

_SHARED = contextvars.ContextVar("microfit_shared_programs", default=False)


@contextmanager
def shared_programs():
    """Within the block, a fit runs the compiled programs of its model's family, the
    anisotropic model with a diffuse lobe (answers equal to rounding;
    :mod:`microfit.fitting._family`). ``microfit compare`` fits its variants inside it."""
    token = _SHARED.set(True)
    try:
        yield
    finally:
        _SHARED.reset(token)


class Family(NamedTuple):
    """The programs that serve a variant: their model and layout, and the variant's place
    in their parameter vector (``z_family = embed @ z + offset``)."""

    model: object
    """The programs' :class:`~microfit.Model`."""
    layout: Layout
    """The programs' layout."""
    embed: np.ndarray
    """``(P_family, P)``: 1 where a family entry is (a copy of) the variant's entry."""
    offset: np.ndarray
    """``(P_family,)``: the held values of the entries the variant lacks (0 elsewhere)."""
    own: np.ndarray
    """``(P,)``: for each entry of the variant, one family entry that holds it."""
    candidates: np.ndarray
    """The family grid's candidates that are the variant's, in the variant's grid order."""

    def full(self, z):
        """The family's vector from the variant's ``z``."""
        z = np.asarray(z)
        return (self.embed.astype(z.dtype) @ z + self.offset.astype(z.dtype)).astype(z.dtype)

    def project(self, jtj, g):
        """The variant's ``(J^T J, J^T r)`` from the family's."""
        e = self.embed.astype(jtj.dtype)
        return e.T @ jtj @ e, e.T @ g


def family_of(model, layout, fixed, n_channels):
    """The :class:`Family` serving ``model`` (free entries ``layout``, fixed names
    ``fixed``) on a table of ``n_channels`` inside :func:`shared_programs`, or ``None``
    (outside it, or when the model is its own family)."""
    if not _SHARED.get() or (model.diffuse and model.anisotropic):
        return None
    big = replace(model, diffuse=True, anisotropic=True)
    allowed = set(big.param_names) | set(big.optional_param_names)
    if any(name not in allowed for name in fixed):
        return None  # (an isotropic alpha held fixed has no place in the family)
    family = layout_for(big, fixed, n_channels)
    start = dict(zip(family.names, np.cumsum((0,) + family.sizes[:-1]).tolist()))
    embed = np.zeros((family.size, layout.size))
    offset = np.zeros(family.size)
    own = np.zeros(layout.size, dtype=int)
    k = 0
    for name, size in zip(layout.names, layout.sizes):
        targets = ("alpha_x", "alpha_y") if name == "alpha" else (name,)
        for j in range(size):
            for target in targets:
                embed[start[target] + j, k] = 1.0
            own[k] = start[targets[0]] + j
            k += 1
    if not model.diffuse:
        i = start["diffuse_albedo"]
        offset[i : i + n_channels] = float(to_unconstrained("diffuse_albedo", np.float64(0.0),
                                                            np))
    # (rotation, when the variant is isotropic, is held at z = 0: offset 0.)
    n_shapes = len(grid_shapes(big)) // len(grid_shapes(model)) if not model.anisotropic else 1
    candidates = np.arange(0, len(grid_shapes(big)), n_shapes)  # shape (1, 0) first per alpha
    return Family(big, family, embed, offset, own, candidates)
