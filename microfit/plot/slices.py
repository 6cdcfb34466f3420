"""Slices of the BRDF: in-plane (fixed incidence) or half/difference (fixed theta_d, phi_d),
with the data on the slice, the fit, and the data and credible band relative to the fit.

References
----------
S. Rusinkiewicz, "A New Change of Variables for Efficient BRDF Representation", EGWR 1998.
"""

from __future__ import annotations

import math

import numpy as np

from ._canvas import (channel_indices, channel_style, check_output, new_figure,
                      save_figure)
from ._draws import credible_band, evaluate, model_params, parameter_draws
from ._geometry import (in_plane_rows, incidences, jitted_frames, rusinkiewicz, to_direction,
                        wrap180, x64)

__all__ = ["MIN_SLICE_SAMPLES", "slice_plot"]

#: An in-plane slice needs this many samples; with fewer (a scattered geometry) the panel
#: shows every sample against theta_h instead.
MIN_SLICE_SAMPLES = 8


class _Slice:
    """What a slice draws: curve geometry ``x, wi, wo``, data ``rows`` at ``x_data``, words."""

    def __init__(self, x, wi, wo, rows, x_data, xlabel, title, scattered=False):
        self.x, self.wi, self.wo = x, wi, wo
        self.rows, self.x_data = rows, x_data
        self.xlabel, self.title, self.scattered = xlabel, title, scattered


def _best_in_plane(table, tol, azimuth=None):
    """``((theta_i, phi_i), n, offset)``: the incidence with the most in-plane samples,
    nearest ``azimuth`` (mod 180) first, and its offset from it (degrees)."""
    inc, _, _ = incidences(table)
    candidates = [(float(t), float(p)) for t, p in inc]
    if azimuth is not None:  # at normal incidence every azimuth is a plane of incidence
        candidates += [(t, float(azimuth)) for t, _ in candidates if t < 1e-6]
    best, best_key = (45.0, 0.0), None
    for t_i, p_i in candidates:
        n = len(in_plane_rows(table, t_i, p_i, tol)[0])
        off = 0.0 if azimuth is None else abs(wrap180(2 * (p_i - azimuth))) / 2
        key = (n >= MIN_SLICE_SAMPLES, -round(off), n)
        if best_key is None or key > best_key:
            best, best_key = (float(t_i), float(p_i)), key
    return best, best_key[2] if best_key else 0, -best_key[1] if best_key else 0.0


def _phi_window(phi, centre, width, period=180.0):
    """``|phi - centre| < width`` modulo ``period`` (degrees)."""
    d = (np.asarray(phi) - centre + 0.5 * period) % period - 0.5 * period
    return np.abs(d) < width


def in_plane_slice(result, table, theta_i, phi_i, tol, azimuth):
    if theta_i is None:
        (theta_i, best_phi), _, off = _best_in_plane(table, tol, azimuth)
        if azimuth is not None and result.model.anisotropic and off > 22.5:
            # No plane of incidence near this azimuth: the samples near it instead.
            return _scattered_slice(result, table, azimuth)
        phi_i = best_phi if phi_i is None else phi_i
    phi_i = 0.0 if phi_i is None else float(phi_i)
    rows, x_data = in_plane_rows(table, float(theta_i), phi_i, tol)
    if len(rows) < MIN_SLICE_SAMPLES:
        return _scattered_slice(result, table, azimuth)
    x = np.linspace(-89.0, 89.0, 179)
    wo = to_direction(np.abs(x), np.where(x < 0, phi_i, phi_i + 180.0))
    wi = np.broadcast_to(to_direction(theta_i, phi_i), wo.shape)
    return _Slice(x, wi, wo, rows, x_data, "signed theta_o (deg; specular side > 0)",
                  f"in-plane slice, theta_i = {theta_i:.3g} deg, phi_i = {phi_i:.3g} deg")


def _scattered_slice(result, table, azimuth):
    """Every sample (within 22.5 deg of ``azimuth`` in phi_h, anisotropic) against theta_h."""
    th_h, ph_h, _, _ = rusinkiewicz(table)
    keep = np.ones(table.n_samples, bool)
    words = "every sample"
    if azimuth is not None and result.model.anisotropic:
        keep = _phi_window(ph_h, azimuth, 22.5)
        words = f"samples with phi_h within 22.5 deg of {azimuth:.3g} deg"
    rows = np.flatnonzero(keep)
    order = rows[np.argsort(th_h[rows])]
    return _Slice(th_h[order], table.wi[order], table.wo[order], order, th_h[order],
                  "theta_h (deg)", f"{words} against theta_h\n(no in-plane slice in this "
                  "geometry; the fit at each sample)", scattered=True)


def half_difference_slice(result, table, theta_d, phi_d, phi_h, tol):
    th_h, ph_h, th_d, ph_d = rusinkiewicz(table)
    aniso = result.model.anisotropic
    phi_h = 0.0 if phi_h is None else float(phi_h)
    on_h = _phi_window(ph_h, phi_h, tol) if aniso else np.ones(table.n_samples, bool)

    def selected(t_d, p_d):
        # phi_d and phi_d + 180 are the same slice (reciprocity); within tol of both angles.
        return on_h & (np.abs(th_d - t_d) < tol) & _phi_window(ph_d, p_d, 2 * tol)

    if theta_d is None or phi_d is None:
        best, best_n = (20.0, 90.0), -1
        for t_d in (theta_d,) if theta_d is not None else np.arange(5.0, 65.0, 5.0):
            for p_d in (phi_d,) if phi_d is not None else (90.0, 0.0, 45.0, 135.0):
                n = int(np.sum(selected(t_d, p_d)))
                if n > best_n:
                    best, best_n = (float(t_d), float(p_d)), n
        theta_d, phi_d = best
    theta_d, phi_d = float(theta_d), float(phi_d)
    keep = selected(theta_d, phi_d)
    x = np.linspace(0.0, 89.0, 179)
    with x64():
        angles = np.broadcast_arrays(np.radians(x), math.radians(phi_h), math.radians(theta_d),
                                     math.radians(phi_d))
        wi, wo = (np.asarray(v) for v in jitted_frames("vectors_from_rusinkiewicz")(*angles))
    valid = (wi[:, 2] > 1e-6) & (wo[:, 2] > 1e-6)
    rows = np.flatnonzero(keep)
    title = (f"half/difference slice, theta_d = {theta_d:.3g}, phi_d = {phi_d:.3g}"
             + (f", phi_h = {phi_h:.3g}" if aniso else "")
             + f" deg\n(data within {tol:g} deg, phi_d within {2 * tol:g} deg)")
    return _Slice(x[valid], wi[valid], wo[valid], rows, th_h[rows], "theta_h (deg)", title)


def draw_slice(axes, result, table, posterior, sl, chans, level, n_draws, seed):
    """Draw slice ``sl`` into ``axes = (main, residual or None, band or None)``."""
    ax, res_ax, band_ax = axes
    model = result.model
    params = model_params(result)
    fitted = evaluate(model, params, sl.wi, sl.wo)
    draws, source = parameter_draws(result, posterior, n_draws, seed)
    lower, upper = credible_band(model, draws, sl.wi, sl.wo, level)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel_lo = 100 * (lower / fitted - 1)
        rel_hi = 100 * (upper / fitted - 1)
    width = float(np.nanmax(np.abs(np.concatenate([rel_lo[:, chans], rel_hi[:, chans]]))))
    at_data = (evaluate(model, params, table.wi[sl.rows], table.wo[sl.rows])
               if len(sl.rows) else None)
    from matplotlib.legend_handler import HandlerTuple

    handles, labels, res_values = [], [], []
    for c in chans:
        st = channel_style(table.channels, c)
        parts = []
        if sl.scattered:
            parts += ax.plot(sl.x, fitted[:, c], ".", ms=2.5, color=st["color"], alpha=0.7)
        else:
            band = ax.fill_between(sl.x, lower[:, c], upper[:, c], color=st["color"],
                                   alpha=0.3, lw=0)
            parts += ax.plot(sl.x, fitted[:, c], color=st["color"], ls=st["ls"], lw=1.4)
        if len(sl.rows):
            parts += ax.plot(sl.x_data, table.values[sl.rows, c], st["marker"], ms=3.5,
                             mfc="none", mew=0.9, color=st["color"], ls="none")
        handles.append(tuple(parts))
        labels.append(st["label"])
        if res_ax is not None and len(sl.rows):
            rel = 100 * (table.values[sl.rows, c] / at_data[:, c] - 1)
            res_values.append(rel)
            res_ax.plot(sl.x_data, rel, st["marker"], ms=3, mfc="none", mew=0.8,
                        color=st["color"], ls="none")
        if band_ax is not None:
            if sl.scattered:
                band_ax.plot(sl.x, rel_hi[:, c], ".", ms=2, color=st["color"])
                band_ax.plot(sl.x, rel_lo[:, c], ".", ms=2, color=st["color"])
            else:
                band_ax.fill_between(sl.x, rel_lo[:, c], rel_hi[:, c], color=st["color"],
                                     alpha=0.12, lw=0)
                band_ax.plot(sl.x, rel_hi[:, c], color=st["color"], ls=st["ls"], lw=1.0)
                band_ax.plot(sl.x, rel_lo[:, c], color=st["color"], ls=st["ls"], lw=1.0)
    if not sl.scattered:
        handles.append(band)
        labels.append(f"{level:.0%} {source}\nband (max\n{width:.2g} %)")
    fit_words = "fit at each sample" if sl.scattered else "fit (line)"
    labels[0] = f"{labels[0]}: {fit_words},\ndata (markers)" if len(sl.rows) else labels[0]
    ax.legend(handles, labels, handler_map={tuple: HandlerTuple(ndivide=None)}, fontsize=7,
              loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    if not len(sl.rows):
        ax.text(0.5, 0.95, "no samples of the table on this slice", transform=ax.transAxes,
                ha="center", va="top", fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("BRDF (1/sr)")
    ax.set_title(sl.title, fontsize=9)
    last = ax
    if res_ax is not None:
        res_ax.axhline(0.0, color="0.3", lw=0.8)
        res_ax.set_ylabel("data / fit - 1 (%)", fontsize=8)
        if len(sl.rows):  # the range of the data (a stray outlier may fall outside)
            ys = np.concatenate(res_values)
            lim = max(float(np.quantile(np.abs(ys[np.isfinite(ys)]), 0.99)), 1e-3)
            res_ax.set_ylim(-1.15 * lim, 1.15 * lim)
        last = res_ax
    if band_ax is not None:
        band_ax.axhline(0.0, color="0.3", lw=0.8)
        band_ax.set_ylabel(f"{level:.0%} band / fit - 1 (%)", fontsize=8)
        band_ax.set_title(f"{level:.0%} {source} band relative to the fit (widest "
                          f"{width:.2g} %)", fontsize=8)
        last = band_ax
    for a in axes:
        if a is not None and a is not last:
            a.tick_params(labelbottom=False)
    last.set_xlabel(sl.xlabel)


def slice_plot(result, table, posterior=None, *, kind="in-plane", theta_i=None, phi_i=None,
               theta_d=None, phi_d=None, phi_h=None, channel=None, level=0.9, n_draws=200,
               tol=2.5, seed=0, ax=None, path=None, force=False):
    """A 1-D slice of the BRDF: data on the slice, the fit, and its ``level`` credible band.

    Parameters
    ----------
    result : FitResult
    table : MeasurementTable
    posterior : Posterior, optional
        Draws for the band; without it the band is that of the Laplace approximation
        (draws from ``N(params, covariance)``).
    kind : {"in-plane", "half-difference"}
        ``"in-plane"``: fixed incidence ``(theta_i, phi_i)`` (degrees; default: the table's
        incidence with the most in-plane samples, nearest ``phi_h`` for an anisotropic
        model), BRDF against the signed exitant angle (positive on the specular side); a
        table with fewer than ``MIN_SLICE_SAMPLES`` in-plane samples at any incidence (a
        random geometry) is shown sample by sample against theta_h instead, the fit at each
        sample. ``"half-difference"``: BRDF against ``theta_h`` at fixed ``theta_d`` and
        ``phi_d`` (degrees; default: the pair with the most samples on the slice), and
        ``phi_h`` for anisotropic models; data within ``tol`` of ``theta_d`` (and of
        ``phi_h``), within ``2 tol`` of ``phi_d`` (mod 180, reciprocity).
    phi_h : float, optional
        Azimuth (degrees) of the half vector (anisotropic: the slice's azimuth; default 0).
    channel : int or str, optional
        One channel; default all.
    level : float
        Credible level of the band (0.9: the 5-95 % band).
    n_draws : int
        Parameter draws for the band.
    tol : float
        Angular tolerance (degrees) for selecting data on the slice.
    ax : matplotlib Axes, optional
        Draw the main panel into these axes (the band's width is then stated in the legend).
        A new figure has two panels below: the data relative to the fit, and the band
        relative to the fit, in per cent (where a band of a few per cent can be seen).
    path, force
        Write the figure to ``path`` (atomically; an existing file only with ``force``).

    Returns
    -------
    matplotlib.figure.Figure
    """
    if kind not in ("in-plane", "half-difference"):
        raise ValueError(f"unknown kind {kind!r}; valid: 'in-plane', 'half-difference'")
    path = check_output(path, force)
    chans = channel_indices(table, channel)
    if ax is None:
        fig = new_figure((7.6, 7.0))
        axes = tuple(fig.subplots(3, 1, sharex=True, height_ratios=(3, 1.3, 1.1)))
    else:
        fig, axes = ax.figure, (ax, None, None)
    if kind == "in-plane":
        sl = in_plane_slice(result, table, theta_i, phi_i, tol, phi_h)
    else:
        sl = half_difference_slice(result, table, theta_d, phi_d, phi_h, tol)
    draw_slice(axes, result, table, posterior, sl, chans, level, n_draws, seed)
    save_figure(fig, path, force)
    return fig



def slice_axes(fig, spec):
    """A slice's three stacked axes (main, data / fit, band / fit) in a grid cell."""
    sub = spec.subgridspec(3, 1, height_ratios=(3, 1.2, 1.0), hspace=0.05)
    main = fig.add_subplot(sub[0])
    return main, fig.add_subplot(sub[1], sharex=main), fig.add_subplot(sub[2], sharex=main)
