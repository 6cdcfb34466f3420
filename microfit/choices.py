"""The names a user may choose, in one home that imports nothing.

The physics modules (:mod:`microfit.ndf`, :mod:`microfit.masking`, :mod:`microfit.fresnel`,
:mod:`microfit.roughness`), the solvers, the losses and the export targets re-export these
tuples, and the ``microfit`` command's parsers read them here: so ``microfit --help``, every
subcommand's ``--help`` and every usage error are answered without importing JAX or numpy.
"""

from __future__ import annotations

__all__ = ["CONVENTIONS", "EXPORT_TARGETS", "FRESNELS", "LOSSES", "MASKINGS", "NDFS", "SOLVERS"]

#: The valid NDF names (:func:`microfit.ndf.D`).
NDFS = ("ggx", "beckmann")

#: The valid masking names of :class:`microfit.Model`.
MASKINGS = ("smith-correlated", "smith-separable", "schlick-direct", "schlick-ibl")

#: The valid Fresnel terms.
FRESNELS = ("schlick", "conductor", "dielectric")

#: Perceptual-roughness conventions: ``"squared"`` (alpha = r^2, the default), ``"linear"``.
CONVENTIONS = ("squared", "linear")

#: The residuals a least-squares fit may minimise (:mod:`microfit.fitting.losses`).
LOSSES = ("log", "relative", "cosine", "sigma", "robust")

#: The least-squares solvers (:mod:`microfit.fitting._solver`).
SOLVERS = ("lm", "optimistix-lm", "gauss-newton", "dogleg", "bfgs")

#: The export targets, each a module ``microfit.export.<name>``.
EXPORT_TARGETS = ("gltf", "openpbr", "mitsuba", "blender")
