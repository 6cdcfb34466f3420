"""Per-texel (SVBRDF) fits: many small problems in lanes, tiles, maps."""

from ._solver import SolverConfig as SolverConfig
from ._solver import TexelFit as TexelFit
from ._solver import fit_texels as fit_texels

__all__ = ["SolverConfig", "TexelFit", "fit_texels"]
