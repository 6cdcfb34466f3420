"""The summary figure of a fit (what ``microfit fit --plot FIG.png`` writes)."""

from __future__ import annotations

import math

import numpy as np

from ._canvas import (channel_indices, channel_style, check_output, new_figure,
                      save_figure)
from ._draws import evaluate, model_params
from .hemisphere import anisotropy_map, residual_map
from .slices import draw_slice, half_difference_slice, in_plane_slice, slice_axes

__all__ = ["fit_figure"]


def _measured_vs_fitted(ax, result, table):
    fitted = evaluate(result.model, model_params(result), table.wi, table.wo)
    for c in range(table.n_channels):
        st = channel_style(table.channels, c)
        ax.loglog(table.values[:, c], fitted[:, c], st["marker"], ms=2.5, mfc="none", mew=0.6,
                  color=st["color"], ls="none", label=st["label"])
    positive = table.values[table.values > 0]
    if positive.size:
        span = [positive.min(), positive.max()]
        ax.plot(span, span, color="0.3", lw=0.8)
    ax.set_xlabel("measured (1/sr)")
    ax.set_ylabel("fitted (1/sr)")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title("measured vs fitted", fontsize=9)



def fit_figure(result, table, path=None, force=False, *, posterior=None, level=0.9,
               n_draws=100):
    """The summary figure of a fit (what ``microfit fit --plot FIG.png`` writes).

    Isotropic: the in-plane and half/difference slices (each with the data and the band
    relative to the fit below it), the residual map, measured against fitted. Anisotropic:
    both slices at two azimuths (along the fitted tangent and across it), the anisotropy
    map over the half vector and the residual map.

    Parameters
    ----------
    result : FitResult
    table : MeasurementTable
    path : str or Path, optional
        Write the figure here, atomically (format from the suffix: png, pdf, svg).
    force : bool
        Overwrite an existing ``path``.
    posterior : Posterior, optional
    level : float
    n_draws : int

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    FileExistsError
        ``path`` exists and ``force`` is false (checked before anything is computed).
    """
    path = check_output(path, force)
    m = result.model
    chans = channel_indices(table, None)
    common = dict(level=level, n_draws=n_draws, seed=0)
    if m.anisotropic:
        fig = new_figure((19.0, 11.0))
        grid = fig.add_gridspec(2, 3)
        rot = float(np.degrees(result.params.get("rotation", 0.0)))
        for col, azimuth in enumerate((rot, rot + 90.0)):
            sl = in_plane_slice(result, table, None, None, 2.5, azimuth)
            draw_slice(slice_axes(fig, grid[0, col]), result, table, posterior, sl, chans,
                        **common)
            sl = half_difference_slice(result, table, None, None, azimuth, 2.5)
            draw_slice(slice_axes(fig, grid[1, col]), result, table, posterior, sl, chans,
                        **common)
        anisotropy_map(result, table, ax=fig.add_subplot(grid[0, 2], projection="polar"))
        residual_map(result, table, ax=fig.add_subplot(grid[1, 2]))
    else:
        fig = new_figure((15.0, 11.0))
        grid = fig.add_gridspec(2, 2)
        sl = in_plane_slice(result, table, None, None, 2.5, None)
        draw_slice(slice_axes(fig, grid[0, 0]), result, table, posterior, sl, chans, **common)
        sl = half_difference_slice(result, table, None, None, None, 2.5)
        draw_slice(slice_axes(fig, grid[0, 1]), result, table, posterior, sl, chans, **common)
        residual_map(result, table, ax=fig.add_subplot(grid[1, 0]))
        _measured_vs_fitted(fig.add_subplot(grid[1, 1]), result, table)
    values = []
    for name in ("alpha", "alpha_x", "alpha_y", "rotation", "f0", "diffuse_albedo"):
        if name in result.params and not (name.startswith("alpha_") and not m.anisotropic):
            v = np.atleast_1d(result.params[name])
            if name == "rotation":
                values.append(f"rotation = {math.degrees(float(v[0])):.2f} deg")
            else:
                values.append(f"{name} = " + ", ".join(f"{x:.4g}" for x in v))
    fig.suptitle(f"{m.ndf}{' anisotropic' if m.anisotropic else ''}, {m.masking}, {m.fresnel}"
                 f"{' + diffuse' if m.diffuse else ''}: " + "; ".join(values), fontsize=10)
    save_figure(fig, path, force)
    return fig
