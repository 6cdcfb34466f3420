"""Figures of fits and posteriors (matplotlib, imported lazily, Agg canvas).

Every function builds a :class:`matplotlib.figure.Figure` on an Agg canvas directly, never
through :mod:`matplotlib.pyplot`, so no global backend state is touched: the figures work in
scripts, servers and notebooks alike (in Jupyter a returned figure is shown inline by the
inline backend). Figures written to a ``path`` are written atomically, and an existing file
is kept unless ``force``.

=================  ==========================================================================
function           what it shows
=================  ==========================================================================
``corner_plot``    1-D and 2-D marginals of the posterior, 90 % intervals, truth markable
``slice_plot``     an in-plane (fixed incidence) or half/difference (fixed theta_d) slice of
                   the BRDF: data, fit, and the 90 % credible band of the posterior (or of the
                   Laplace approximation when no posterior is given)
``residual_map``   the log residuals ``log(f / y)`` over (theta_h, theta_d) or over the
                   projected exitant hemisphere
``fit_figure``     the four-panel summary the CLI writes with ``--plot``
=================  ==========================================================================

References
----------
D. Foreman-Mackey, "corner.py: Scatterplot matrices in Python", JOSS 1(2), 24, 2016 (the
layout of the corner plot).
S. Rusinkiewicz, "A New Change of Variables for Efficient BRDF Representation", EGWR 1998.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

__all__ = ["corner_plot", "slice_plot", "residual_map", "fit_figure"]

_CHANNEL_COLOURS = {"r": "tab:red", "g": "tab:green", "b": "tab:blue", "value": "0.2"}
_DEFAULT_COLOURS = ("tab:red", "tab:green", "tab:blue", "tab:orange", "tab:purple", "0.3")


# ---------------------------------------------------------------------- figure plumbing
def _figure(figsize):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _check_path(path, force):
    if path is None:
        return None
    path = Path(path)
    if path.exists() and not force:
        raise FileExistsError(f"{path}: already exists (use --force / force=True to overwrite)")
    if not path.parent.exists():
        raise FileNotFoundError(f"{path}: directory {path.parent} does not exist")
    return path


def _write(fig, path, force, dpi=120):
    """Save ``fig`` to ``path`` atomically; the format follows the suffix (png, pdf, svg)."""
    from .io._atomic import atomic_write

    if path is None:
        return
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=dpi)
    atomic_write(path, buf.getvalue(), force=force)


def _axes(ax, figsize):
    """``(fig, ax)``: the given axes or a new single-axes figure."""
    if ax is not None:
        return ax.figure, ax
    fig = _figure(figsize)
    return fig, fig.add_subplot(1, 1, 1)


def _channel_colours(channels):
    return [_CHANNEL_COLOURS.get(c, _DEFAULT_COLOURS[i % len(_DEFAULT_COLOURS)])
            for i, c in enumerate(channels)]


def _channels(table, channel):
    names = list(table.channels)
    if channel is None:
        return list(range(len(names)))
    if isinstance(channel, str):
        if channel not in names:
            raise ValueError(f"unknown channel {channel!r}; the table has {names}")
        return [names.index(channel)]
    return [int(channel)]


# ---------------------------------------------------------------------- evaluation
def _eval(model, params, wi, wo):
    import jax
    import jax.numpy as jnp

    with jax.enable_x64(True):
        p = {k: jnp.asarray(np.asarray(v, dtype=np.float64)) for k, v in params.items()}
        out = model.eval(p, jnp.asarray(wi, jnp.float64), jnp.asarray(wo, jnp.float64))
        return np.asarray(out, dtype=np.float64)


def _model_params(result):
    names = result.model.param_names + result.model.optional_param_names
    return {k: np.asarray(v, dtype=np.float64) for k, v in result.params.items() if k in names}


def _laplace_draws(result, n, seed):
    """Parameter dicts drawn from the Laplace approximation of the fit (clipped to bounds)."""
    from .params import SPECS

    base = _model_params(result)
    labels = list(result.covariance_names)
    cov = np.nan_to_num(np.asarray(result.covariance, dtype=np.float64))
    if not labels or cov.shape != (len(labels), len(labels)):
        return [base]
    mean = []
    for label in labels:
        name, _, idx = label.partition("[")
        value = np.atleast_1d(base[name])
        mean.append(value[int(idx[:-1])] if idx else float(value[0]))
    rng = np.random.default_rng(seed)
    draws = rng.multivariate_normal(np.array(mean), cov, size=n, method="eigh")
    out = []
    for row in draws:
        params = {k: np.array(v, dtype=np.float64) for k, v in base.items()}
        for label, value in zip(labels, row):
            name, _, idx = label.partition("[")
            spec = SPECS[name]
            if name != "rotation":
                value = min(max(value, max(spec.lower, 1e-6)), spec.upper)
            if idx:
                params[name][int(idx[:-1])] = value
            else:
                params[name] = np.array(value)
        out.append(params)
    return out


def _band(model, draws, wi, wo, level):
    """Equal-tailed ``level`` band of the BRDF over parameter draws: ``(lower, upper)``."""
    values = np.stack([_eval(model, p, wi, wo) for p in draws])
    tail = 0.5 * (1.0 - level)
    return np.quantile(values, tail, axis=0), np.quantile(values, 1.0 - tail, axis=0)


def _draws(result, posterior, n_draws, seed):
    if posterior is not None:
        return posterior.param_draws(n_draws, seed=seed), "posterior"
    return _laplace_draws(result, n_draws, seed), "Laplace"


# ---------------------------------------------------------------------- geometry helpers
def _angles(w):
    theta = np.degrees(np.arccos(np.clip(w[:, 2], -1.0, 1.0)))
    phi = np.degrees(np.arctan2(w[:, 1], w[:, 0]))
    return theta, phi


def _direction(theta_deg, phi_deg):
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    t, p = np.broadcast_arrays(t, p)
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)


def _wrap180(deg):
    return (np.asarray(deg) + 180.0) % 360.0 - 180.0


def _incidences(table, decimals=1):
    """Distinct incidence directions ``(theta_i, phi_i)`` (degrees) and their row counts."""
    theta, phi = _angles(table.wi)
    phi = np.where(theta < 1e-6, 0.0, phi)
    keys = np.round(np.stack([theta, phi], axis=1), decimals)
    uniq, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    return uniq, inverse.ravel(), counts


def _in_plane_rows(table, theta_i, phi_i, tol):
    """Rows at this incidence with ``wo`` in its plane; signed theta_o (specular side > 0)."""
    th_i, ph_i = _angles(table.wi)
    th_o, ph_o = _angles(table.wo)
    normal_incidence = theta_i < 1e-6
    same = np.abs(th_i - theta_i) < tol
    if not normal_incidence:
        same &= np.abs(_wrap180(ph_i - phi_i)) < tol
    back = np.abs(_wrap180(ph_o - phi_i)) < tol  # the light's side
    spec = np.abs(_wrap180(ph_o - phi_i - 180.0)) < tol
    near_pole = th_o < tol
    rows = same & (back | spec | near_pole)
    signed = np.where(back & ~near_pole, -th_o, th_o)
    return np.flatnonzero(rows), signed[rows]


# ---------------------------------------------------------------------- corner plot
def _truth_vector(truth, labels, centre):
    """Truth values in the order of ``labels`` (NaN where unknown); rotation wrapped by pi
    to the copy nearest the posterior's centre."""
    if truth is None:
        return None
    if not isinstance(truth, dict):
        vec = np.asarray(truth, dtype=np.float64).ravel()
        if vec.size != len(labels):
            raise ValueError(f"truth: expected {len(labels)} values, got {vec.size}")
        return vec
    out = np.full(len(labels), np.nan)
    for i, label in enumerate(labels):
        name, _, idx = label.partition("[")
        if name not in truth:
            continue
        value = np.atleast_1d(np.asarray(truth[name], dtype=np.float64))
        k = int(idx[:-1]) if idx else 0
        out[i] = value[k] if value.size > k else value[0]
        if name == "rotation":
            out[i] += math.pi * np.round((centre[i] - out[i]) / math.pi)
    return out


def corner_plot(posterior, truth=None, *, labels=None, bins=30, level=0.9, max_points=4000,
                path=None, force=False):
    """Corner plot of the posterior: histograms on the diagonal, 2-D densities below.

    Parameters
    ----------
    posterior : Posterior or array (M, P)
        A :class:`~microfit.fitting.posterior.Posterior` or flat samples (give ``labels``).
    truth : dict or array, optional
        Values to mark (lines), e.g. the ``params`` of a data_synth truth: ``{"alpha": 0.09,
        "f0": [...]}`` (colour parameters per channel); the rotation is moved by multiples
        of pi next to the posterior (the BRDF is pi-periodic in it).
    labels : sequence of str, optional
        Column labels (default: the posterior's).
    bins : int
    level : float
        The equal-tailed credible interval drawn on the diagonal (dashed).
    max_points : int
        Samples drawn in the 2-D panels (a random subset).
    path, force
        Write the figure to ``path`` (atomically; an existing file only with ``force``).

    Returns
    -------
    matplotlib.figure.Figure
    """
    path = _check_path(path, force)
    if hasattr(posterior, "chain"):
        samples, names = np.asarray(posterior.chain), list(posterior.labels)
    else:
        samples = np.asarray(posterior, dtype=np.float64)
        if samples.ndim != 2:
            raise ValueError(f"samples must have shape (M, P), got {samples.shape}")
        names = [f"p{i}" for i in range(samples.shape[1])]
    if labels is not None:
        if len(labels) != samples.shape[1]:
            raise ValueError(f"{len(labels)} labels for {samples.shape[1]} columns")
        names = list(labels)
    p = samples.shape[1]
    centre = np.median(samples, axis=0)
    true = _truth_vector(truth, names, centre)
    tail = 0.5 * (1.0 - level)
    lo, hi = np.quantile(samples, [tail, 1.0 - tail], axis=0)
    rng = np.random.default_rng(0)
    pts = samples[rng.choice(len(samples), min(max_points, len(samples)), replace=False)]

    fig = _figure((1.9 * p + 0.6, 1.9 * p + 0.6))
    axes = fig.subplots(p, p, squeeze=False)
    spread = np.where(hi > lo, hi - lo, np.maximum(np.abs(centre), 1e-12) * 1e-3)
    limits = [(lo[i] - 0.6 * spread[i], hi[i] + 0.6 * spread[i]) for i in range(p)]
    for i in range(p):
        for j in range(p):
            ax = axes[i, j]
            if j > i:
                ax.set_visible(False)
                continue
            if i == j:
                ax.hist(samples[:, i], bins=bins, range=limits[i], histtype="stepfilled",
                        color="0.75", edgecolor="0.3")
                for x in (lo[i], hi[i]):
                    ax.axvline(x, color="0.3", ls="--", lw=0.8)
                ax.axvline(centre[i], color="0.1", lw=1.0)
                ax.set_yticks([])
                ax.set_title(f"{names[i]} = {centre[i]:.4g}", fontsize=8)
                if true is not None and np.isfinite(true[i]):
                    ax.axvline(true[i], color="tab:orange", lw=1.5)
            else:
                ax.hist2d(pts[:, j], pts[:, i], bins=bins, range=[limits[j], limits[i]],
                          cmap="Greys")
                if true is not None and np.isfinite(true[i]) and np.isfinite(true[j]):
                    ax.axvline(true[j], color="tab:orange", lw=1.0)
                    ax.axhline(true[i], color="tab:orange", lw=1.0)
                    ax.plot(true[j], true[i], "s", color="tab:orange", ms=4)
            ax.set_xlim(limits[j])
            if i != j:
                ax.set_ylim(limits[i])
            ax.tick_params(labelsize=6)
            if i == p - 1:
                ax.set_xlabel(names[j], fontsize=8)
            else:
                ax.set_xticklabels([])
            if j == 0 and i > 0:
                ax.set_ylabel(names[i], fontsize=8)
            elif j > 0:
                ax.set_yticklabels([])
    if true is not None:
        fig.suptitle(f"posterior ({len(samples)} samples); dashed: {level:.0%} interval; "
                     "orange: truth", fontsize=9)
    _write(fig, path, force)
    return fig


# ---------------------------------------------------------------------- slices
def slice_plot(result, table, posterior=None, *, kind="in-plane", theta_i=None, phi_i=None,
               theta_d=None, phi_h=0.0, channel=None, level=0.9, n_draws=200, tol=2.5,
               seed=0, ax=None, path=None, force=False):
    """A 1-D slice of the BRDF: data, the fit, and its ``level`` credible band.

    Parameters
    ----------
    result : FitResult
    table : MeasurementTable
    posterior : Posterior, optional
        Draws for the band; without it the band is that of the Laplace approximation
        (draws from ``N(params, covariance)``).
    kind : {"in-plane", "half-difference"}
        ``"in-plane"``: fixed incidence ``(theta_i, phi_i)`` (degrees; default: the table's
        incidence with the most in-plane samples), BRDF against the signed exitant angle
        (positive on the specular side). ``"half-difference"``: BRDF against ``theta_h`` at
        fixed ``theta_d`` (degrees; default 20), ``phi_d = 90``, ``phi_h`` (degrees); data
        within ``tol`` degrees of that ``theta_d`` (and of ``phi_h`` for anisotropic models).
    channel : int or str, optional
        One channel; default all.
    level : float
        Credible level of the band (0.9: the 5-95 % band).
    n_draws : int
        Parameter draws for the band.
    tol : float
        Angular tolerance (degrees) for selecting data on the slice.
    ax : matplotlib Axes, optional
        Draw into these axes instead of a new figure. A new figure has a second panel below:
        the band and the data relative to the fit, in per cent.
    path, force
        Write the figure to ``path`` (atomically; an existing file only with ``force``).

    Returns
    -------
    matplotlib.figure.Figure
    """
    if kind not in ("in-plane", "half-difference"):
        raise ValueError(f"unknown kind {kind!r}; valid: 'in-plane', 'half-difference'")
    path = _check_path(path, force)
    rel_ax = None
    if ax is None:
        fig = _figure((6.4, 5.6))
        ax, rel_ax = fig.subplots(2, 1, sharex=True, height_ratios=(3, 1.6))
    else:
        fig = ax.figure
    model = result.model
    chans = _channels(table, channel)
    colours = _channel_colours(table.channels)
    if kind == "in-plane":
        if theta_i is None:
            inc, _, _ = _incidences(table)
            best, best_n = (45.0, 0.0), -1
            for t_i, p_i in inc:
                rows, _ = _in_plane_rows(table, t_i, p_i, tol)
                if len(rows) > best_n:
                    best, best_n = (float(t_i), float(p_i)), len(rows)
            theta_i, phi_i = best
        phi_i = 0.0 if phi_i is None else float(phi_i)
        rows, x_data = _in_plane_rows(table, float(theta_i), phi_i, tol)
        x = np.linspace(-89.0, 89.0, 179)
        wo = _direction(np.abs(x), np.where(x < 0, phi_i, phi_i + 180.0))
        wi = np.broadcast_to(_direction(theta_i, phi_i), wo.shape)
        xlabel = "signed theta_o (deg; specular side > 0)"
        title = f"in-plane slice, theta_i = {theta_i:.3g} deg, phi_i = {phi_i:.3g} deg"
    else:
        theta_d = 20.0 if theta_d is None else float(theta_d)
        x = np.linspace(0.0, 89.0, 179)
        with _x64():
            angles = np.broadcast_arrays(np.radians(x), math.radians(phi_h),
                                         math.radians(theta_d), 0.5 * math.pi)
            wi, wo = (np.asarray(v) for v in _jitted("vectors_from_rusinkiewicz")(*angles))
            th_h, ph_h, th_d, _ = (np.degrees(np.asarray(v)) for v in
                                   _jitted("rusinkiewicz_from_vectors")(table.wi, table.wo))
        keep = np.abs(th_d - theta_d) < tol
        if model.anisotropic:
            keep &= np.abs(_wrap180(ph_h - phi_h)) < tol
        valid = (wi[:, 2] > 1e-6) & (wo[:, 2] > 1e-6)
        x, wi, wo = x[valid], wi[valid], wo[valid]
        rows, x_data = np.flatnonzero(keep), th_h[keep]
        xlabel = "theta_h (deg)"
        title = (f"half/difference slice, theta_d = {theta_d:.3g} deg, phi_d = 90 deg"
                 + (f", phi_h = {phi_h:.3g} deg" if model.anisotropic else ""))
    fitted = _eval(model, _model_params(result), wi, wo)
    draws, source = _draws(result, posterior, n_draws, seed)
    lower, upper = _band(model, draws, wi, wo, level)
    for k, c in enumerate(chans):
        first = k == 0
        ax.fill_between(x, lower[:, c], upper[:, c], color=colours[c], alpha=0.25, lw=0,
                        label=f"{level:.0%} {source} band" if first else None)
        ax.plot(x, fitted[:, c], color=colours[c], lw=1.2, label=f"fit ({table.channels[c]})")
        if len(rows):
            ax.plot(x_data, table.values[rows, c], "o", ms=3, mfc="none", color=colours[c],
                    label="data" if first else None)
    if not len(rows):
        ax.text(0.5, 0.95, "no samples of the table on this slice", transform=ax.transAxes,
                ha="center", va="top", fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("BRDF (1/sr)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    if rel_ax is None:
        ax.set_xlabel(xlabel)
    else:
        # The band and the data relative to the fit, where the widths can be seen.
        at_data = _eval(model, _model_params(result), table.wi[rows], table.wo[rows])
        for c in chans:
            rel_ax.fill_between(x, 100 * (lower[:, c] / fitted[:, c] - 1),
                                100 * (upper[:, c] / fitted[:, c] - 1), color=colours[c],
                                alpha=0.25, lw=0)
            if len(rows):
                rel_ax.plot(x_data, 100 * (table.values[rows, c] / at_data[:, c] - 1), "o",
                            ms=3, mfc="none", color=colours[c])
        rel_ax.axhline(0.0, color="0.3", lw=0.8)
        rel_ax.set_xlabel(xlabel)
        rel_ax.set_ylabel("relative to the fit (%)")
    _write(fig, path, force)
    return fig


def _x64():
    import jax

    return jax.enable_x64(True)


_JITTED = {}


def _jitted(name):
    """A jitted function of :mod:`microfit.frames` (one compilation, not one per eager op)."""
    if name not in _JITTED:
        import jax

        from . import frames

        _JITTED[name] = jax.jit(getattr(frames, name))
    return _JITTED[name]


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
    path = _check_path(path, force)
    fig, ax = _axes(ax, (5.5, 4.2))
    fitted = _eval(result.model, _model_params(result), table.wi, table.wo)
    tiny = 1e-12 * max(float(np.max(table.values)), 1e-300)
    res = np.log(np.maximum(fitted, tiny)) - np.log(np.maximum(table.values, tiny))
    chans = _channels(table, channel)
    r = res[:, chans].mean(axis=1)
    if coords == "half-difference":
        with _x64():
            th_h, _, th_d, _ = (np.degrees(np.asarray(v)) for v in
                                _jitted("rusinkiewicz_from_vectors")(table.wi, table.wo))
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
    _write(fig, path, force)
    return fig


# ---------------------------------------------------------------------- summary figure
def fit_figure(result, table, path=None, force=False, *, posterior=None, level=0.9,
               n_draws=100):
    """The four-panel summary of a fit (what ``microfit fit --plot FIG.png`` writes).

    In-plane and half/difference slices with the ``level`` band (posterior if given, else
    Laplace), the residual map, and measured against fitted values.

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
    path = _check_path(path, force)
    fig = _figure((12.0, 8.5))
    axes = fig.subplots(2, 2)
    slice_plot(result, table, posterior, kind="in-plane", level=level, n_draws=n_draws,
               ax=axes[0, 0])
    slice_plot(result, table, posterior, kind="half-difference", level=level,
               n_draws=n_draws, ax=axes[0, 1])
    residual_map(result, table, ax=axes[1, 0])
    ax = axes[1, 1]
    fitted = _eval(result.model, _model_params(result), table.wi, table.wo)
    colours = _channel_colours(table.channels)
    for c, name in enumerate(table.channels):
        ax.loglog(table.values[:, c], fitted[:, c], ".", ms=2, color=colours[c], label=name)
    positive = table.values[table.values > 0]
    if positive.size:
        span = [positive.min(), positive.max()]
        ax.plot(span, span, color="0.3", lw=0.8)
    ax.set_xlabel("measured (1/sr)")
    ax.set_ylabel("fitted (1/sr)")
    ax.legend(fontsize=7)
    ax.set_title("measured vs fitted", fontsize=9)
    values = []
    for name in ("alpha", "alpha_x", "alpha_y", "rotation", "f0", "diffuse_albedo"):
        if name in result.params and not (name.startswith("alpha_") and "alpha" in result.params):
            v = np.atleast_1d(result.params[name])
            values.append(f"{name} = " + ", ".join(f"{x:.4g}" for x in v))
    m = result.model
    fig.suptitle(f"{m.ndf}{' anisotropic' if m.anisotropic else ''}, {m.masking}, {m.fresnel}"
                 f"{' + diffuse' if m.diffuse else ''}: " + "; ".join(values), fontsize=9)
    _write(fig, path, force)
    return fig
