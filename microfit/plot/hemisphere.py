"""Maps over the hemisphere: the fitted BRDF over the half vector (anisotropy) and the log
residuals over (theta_h, theta_d) or the projected exitant hemisphere."""

from __future__ import annotations

import math

import numpy as np

from ._canvas import (CHANNEL_WORDS, axes_of, channel_indices, check_output, new_figure,
                      save_figure)
from ._draws import evaluate, model_params
from ._geometry import jitted_frames, rusinkiewicz, x64

__all__ = ["anisotropy_map", "residual_map"]


def anisotropy_map(result, table=None, *, theta_d=10.0, channel=None, theta_h_max=None,
                   tol=5.0, ax=None, path=None, force=False):
    """The fitted BRDF over the half vector, polar: radius theta_h, angle phi_h.

    At a small ``theta_d`` (``phi_d = 90``) the BRDF follows the normal distribution, so an
    isotropic lobe is round and an anisotropic one an ellipse whose long axis is the fitted
    tangent (drawn, with the rotation in degrees). The table's samples within ``tol`` of
    that ``theta_d`` are drawn on the same colour scale (black edges).

    Parameters
    ----------
    result : FitResult
    table : MeasurementTable, optional
    theta_d : float
        Difference angle of the map (degrees).
    channel : int or str, optional
        Default: the channel with the largest fitted values.
    theta_h_max : float, optional
        Outer radius (degrees); default 2.5 times the larger roughness width's angle.
    tol : float
    ax : matplotlib Axes with ``projection="polar"``, optional
    path, force

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.colors import LogNorm

    path = check_output(path, force)
    if ax is None:
        fig = new_figure((5.6, 4.8))
        ax = fig.add_subplot(1, 1, 1, projection="polar")
    else:
        fig = ax.figure
    params = model_params(result)
    a_max = float(max(np.max(params.get(k, 0.0)) for k in ("alpha", "alpha_x", "alpha_y")
                      if k in params))
    if theta_h_max is None:
        theta_h_max = min(85.0, max(10.0, 2.5 * math.degrees(math.atan(a_max))))
    th = np.linspace(0.0, theta_h_max, 60)
    ph = np.linspace(-180.0, 180.0, 121)
    T, P = np.meshgrid(th, ph)
    with x64():
        angles = np.broadcast_arrays(np.radians(T.ravel()), np.radians(P.ravel()),
                                     math.radians(theta_d), 0.5 * math.pi)
        wi, wo = (np.asarray(v) for v in jitted_frames("vectors_from_rusinkiewicz")(*angles))
    values = evaluate(result.model, params, wi, wo)
    if channel is None:
        c = int(np.argmax(values.max(axis=0)))
    else:
        c = channel_indices(table, channel)[0] if table is not None else int(channel)
    F = values[:, c].reshape(T.shape)
    positive = F[F > 0]
    norm = LogNorm(vmin=max(positive.min(), positive.max() * 1e-4), vmax=positive.max())
    mesh = ax.pcolormesh(np.radians(P), T, np.maximum(F, norm.vmin), norm=norm, cmap="magma",
                         shading="auto")
    ax.contour(np.radians(P), T, F, levels=np.geomspace(norm.vmin, norm.vmax, 6)[1:-1],
               colors="white", linewidths=0.6, norm=norm)
    if result.model.anisotropic:
        rot = float(np.degrees(result.params.get("rotation", 0.0)))
        for a in (rot, rot + 180.0):
            ax.plot([0, math.radians(a)], [0, theta_h_max], color="cyan", lw=1.2)
    if table is not None:
        th_h, ph_h, th_d, _ = rusinkiewicz(table)
        keep = (np.abs(th_d - theta_d) < tol) & (th_h <= theta_h_max)
        if np.any(keep):
            ax.scatter(np.radians(ph_h[keep]), th_h[keep], c=np.maximum(table.values[keep, c],
                       norm.vmin), norm=norm, cmap="magma", s=14, edgecolors="k", lw=0.4)
    ax.set_ylim(0, theta_h_max)
    ax.tick_params(labelsize=7)
    ax.set_rlabel_position(200)
    name = table.channels[c] if table is not None else str(c)
    fig.colorbar(mesh, ax=ax, label=f"fitted BRDF {CHANNEL_WORDS.get(name, name)} (1/sr)",
                 shrink=0.8, pad=0.1)
    tangent = (f"; cyan: the fitted tangent (rotation "
               f"{math.degrees(float(result.params['rotation'])):.1f} deg)"
               if result.model.anisotropic else "")
    ax.set_title(f"fit over the half vector (radius theta_h deg, angle phi_h), theta_d = "
                 f"{theta_d:g} deg\n" + ("dots: data" if table is not None else "") + tangent,
                 fontsize=8)
    save_figure(fig, path, force)
    return fig


# ---------------------------------------------------------------------- residuals
def residual_map(result, table, *, channel=None, coords="half-difference", ax=None,
                 path=None, force=False):
    """Map of the log residuals ``log(f_fit / y)`` of every sample.

    Parameters
    ----------
    result : FitResult
    table : MeasurementTable
    channel : int or str, optional
        One channel; default the mean over channels.
    coords : {"half-difference", "projected"}
        ``(theta_h, theta_d)`` in degrees, or the exitant direction projected on the
        surface plane (``x = sin(theta_o) cos(phi_o)``, ``y = sin(theta_o) sin(phi_o)``).
    ax : matplotlib Axes, optional
    path, force
        Write the figure to ``path`` (atomically; an existing file only with ``force``).

    Returns
    -------
    matplotlib.figure.Figure
    """
    if coords not in ("half-difference", "projected"):
        raise ValueError(f"unknown coords {coords!r}; valid: 'half-difference', 'projected'")
    path = check_output(path, force)
    fig, ax = axes_of(ax, (5.5, 4.2))
    fitted = evaluate(result.model, model_params(result), table.wi, table.wo)
    tiny = 1e-12 * max(float(np.max(table.values)), 1e-300)
    res = np.log(np.maximum(fitted, tiny)) - np.log(np.maximum(table.values, tiny))
    chans = channel_indices(table, channel)
    r = res[:, chans].mean(axis=1)
    if coords == "half-difference":
        th_h, _, th_d, _ = rusinkiewicz(table)
        xs, ys, xl, yl = th_h, th_d, "theta_h (deg)", "theta_d (deg)"
    else:
        xs, ys, xl, yl = table.wo[:, 0], table.wo[:, 1], "wo x", "wo y"
        ax.set_aspect("equal")
    lim = float(np.quantile(np.abs(r), 0.99)) or 1e-6
    sc = ax.scatter(xs, ys, c=r, s=6, cmap="RdBu_r", vmin=-lim, vmax=lim)
    fig.colorbar(sc, ax=ax, label="log(f_fit / y)")
    ax.set_xlabel(xl)
    ax.set_ylabel(yl)
    which = "mean over channels" if channel is None else f"channel {table.channels[chans[0]]}"
    ax.set_title(f"log residuals ({which}); RMS {np.sqrt(np.mean(res ** 2)):.3g}", fontsize=9)
    save_figure(fig, path, force)
    return fig
