"""Figures of fits and posteriors (matplotlib, imported lazily, Agg canvas).

Every function builds a :class:`matplotlib.figure.Figure` on an Agg canvas directly, never
through :mod:`matplotlib.pyplot`, so no global backend state is touched: the figures work in
scripts, servers and notebooks alike (in Jupyter a returned figure is shown inline by the
inline backend). Figures written to a ``path`` are written atomically, and an existing file
is kept unless ``force``.

=================  ==========================================================================
function           what it shows
=================  ==========================================================================
``corner_plot``    1-D and 2-D marginals of the posterior, titles ``q50 +(q84-q50) -(q50-q16)``,
                   90 % intervals, truth markable; R/G/B labels, rotation in degrees
``slice_plot``     an in-plane (fixed incidence) or half/difference (fixed theta_d, phi_d)
                   slice of the BRDF: data on the slice, fit, and below it the data relative
                   to the fit and the ``level`` credible band relative to the fit (posterior,
                   or Laplace without one), where its width can be seen
``anisotropy_map`` the fitted BRDF over the half vector (theta_h, phi_h) at a small theta_d,
                   polar: the lobe's elongation and its axis are the anisotropy; the data near
                   that theta_d on the same colour scale
``residual_map``   the log residuals ``log(f / y)`` over (theta_h, theta_d) or over the
                   projected exitant hemisphere
``fit_figure``     the summary the CLI writes with ``--plot`` (anisotropic fits: slices at two
                   azimuths and the anisotropy map)
=================  ==========================================================================

Honest by construction: data are drawn on a slice only when they lie on it (within ``tol``
in every angle that defines it); a scattered geometry with no in-plane data is shown sample by
sample against theta_h instead of by a 3-point slice; channels differ in colour, marker and
line style (a grey material's R, G and B lines lie on top of each other and still show);
legends sit beside the data, not on it.

References
----------
D. Foreman-Mackey, "corner.py: Scatterplot matrices in Python", JOSS 1(2), 24, 2016 (the
layout and titles of the corner plot).
S. Rusinkiewicz, "A New Change of Variables for Efficient BRDF Representation", EGWR 1998.
"""


from .corner import corner_plot as corner_plot
from .hemisphere import anisotropy_map as anisotropy_map
from .hemisphere import residual_map as residual_map
from .slices import MIN_SLICE_SAMPLES as MIN_SLICE_SAMPLES
from .slices import slice_plot as slice_plot
from .summary import fit_figure as fit_figure

__all__ = ["corner_plot", "slice_plot", "anisotropy_map", "residual_map", "fit_figure"]
