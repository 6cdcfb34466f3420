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

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

__all__ = ["corner_plot", "slice_plot", "anisotropy_map", "residual_map", "fit_figure"]

_CHANNEL_COLOURS = {"r": "tab:red", "g": "tab:green", "b": "tab:blue", "value": "0.2"}
_DEFAULT_COLOURS = ("tab:red", "tab:green", "tab:blue", "tab:orange", "tab:purple", "0.3")
_MARKERS = ("o", "s", "^", "D", "v", "P")
_LINESTYLES = ("-", (0, (5, 3)), (0, (1.5, 1.5)), "-.", (0, (8, 2, 1, 2)), "-")
_CHANNEL_WORDS = {"r": "R", "g": "G", "b": "B"}

#: An in-plane slice needs this many samples; with fewer (a scattered geometry) the panel
#: shows every sample against theta_h instead.
MIN_SLICE_SAMPLES = 8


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
    from .io.atomic import atomic_write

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


def _channel_style(channels, c):
    """Colour, marker, line style and label of channel ``c`` (distinct in all three)."""
    return dict(color=_channel_colours(channels)[c], marker=_MARKERS[c % len(_MARKERS)],
                ls=_LINESTYLES[c % len(_LINESTYLES)],
                label=_CHANNEL_WORDS.get(channels[c], channels[c]))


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
    from .frames import spherical_to_vector

    return spherical_to_vector(np.radians(theta_deg), np.radians(phi_deg), xp=np)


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


def _axis_label(label, channels=("r", "g", "b")):
    """``"f0[1]"`` -> ``"f0 G"``; ``"rotation"`` -> ``"rotation (deg)"``."""
    name, _, idx = label.partition("[")
    if name == "rotation":
        return "rotation (deg)"
    if idx:
        i = int(idx[:-1])
        channel = channels[i] if i < len(channels) else str(i)
        return f"{name} {_CHANNEL_WORDS.get(channel, channel)}"
    return name


def _title(name, q16, q50, q84):
    """corner.py's title: ``name = q50 +(q84 - q50) -(q50 - q16)`` (mathtext)."""
    up, down = q84 - q50, q50 - q16
    digits = max(1, int(math.ceil(-math.log10(max(min(up, down), 1e-300)))) + 1) \
        if min(up, down) > 0 else 4
    digits = min(digits, 8)
    return (f"{name} = ${q50:.{digits}f}^{{+{up:.{digits}f}}}_{{-{down:.{digits}f}}}$")


def corner_plot(posterior, truth=None, *, labels=None, bins=30, level=0.9, max_points=4000,
                path=None, force=False):
    """Corner plot of the posterior: histograms on the diagonal, 2-D densities below.

    Titles give the median with the distances to the 16th and 84th percentiles
    (``q50 +(q84 - q50) -(q50 - q16)``, as corner.py); colour entries are labelled R/G/B,
    the rotation is shown in degrees.

    Parameters
    ----------
    posterior : Posterior or array (M, P)
        A :class:`~microfit.fitting.posterior.Posterior` or flat samples (give ``labels``).
    truth : dict or array, optional
        Values to mark (lines), e.g. the ``params`` of a data_synth truth: ``{"alpha": 0.09,
        "f0": [...]}`` (colour parameters per channel; rotation in radians); the rotation is
        moved by multiples of pi next to the posterior (the BRDF is pi-periodic in it).
    labels : sequence of str, optional
        Column labels (default: the posterior's, e.g. ``"f0[0]"``).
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
    from matplotlib.ticker import MaxNLocator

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
    samples = samples.copy()
    for i, name in enumerate(names):  # the rotation in degrees
        if name.partition("[")[0] == "rotation":
            samples[:, i] = np.degrees(samples[:, i])
            centre[i] = math.degrees(centre[i])
            if true is not None:
                true[i] = math.degrees(true[i])
    shown = [_axis_label(n) for n in names]
    tail = 0.5 * (1.0 - level)
    lo, hi = np.quantile(samples, [tail, 1.0 - tail], axis=0)
    q16, q84 = np.quantile(samples, [0.16, 0.84], axis=0)
    rng = np.random.default_rng(0)
    pts = samples[rng.choice(len(samples), min(max_points, len(samples)), replace=False)]

    size = 2.1 * p + 0.8
    fig = _figure((size, size))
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
                ax.set_title(_title(shown[i], q16[i], centre[i], q84[i]), fontsize=9)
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
                ax.yaxis.set_major_locator(MaxNLocator(3))
            ax.xaxis.set_major_locator(MaxNLocator(3))
            ax.tick_params(labelsize=8)
            if i == p - 1:
                ax.set_xlabel(shown[j], fontsize=10)
                for tick in ax.get_xticklabels():
                    tick.set_rotation(40)
                    tick.set_ha("right")
            else:
                ax.set_xticklabels([])
            if j == 0 and i > 0:
                ax.set_ylabel(shown[i], fontsize=10)
            elif j > 0:
                ax.set_yticklabels([])
    words = f"posterior ({len(samples)} samples); dashed: {level:.0%} interval"
    fig.suptitle(words + ("; orange: truth" if true is not None else ""), fontsize=10)
    _write(fig, path, force)
    return fig


# ---------------------------------------------------------------------- slices
class _Slice:
    """What a slice draws: curve geometry ``x, wi, wo``, data ``rows`` at ``x_data``, words."""

    def __init__(self, x, wi, wo, rows, x_data, xlabel, title, scattered=False):
        self.x, self.wi, self.wo = x, wi, wo
        self.rows, self.x_data = rows, x_data
        self.xlabel, self.title, self.scattered = xlabel, title, scattered


def _best_in_plane(table, tol, azimuth=None):
    """``((theta_i, phi_i), n, offset)``: the incidence with the most in-plane samples,
    nearest ``azimuth`` (mod 180) first, and its offset from it (degrees)."""
    inc, _, _ = _incidences(table)
    candidates = [(float(t), float(p)) for t, p in inc]
    if azimuth is not None:  # at normal incidence every azimuth is a plane of incidence
        candidates += [(t, float(azimuth)) for t, _ in candidates if t < 1e-6]
    best, best_key = (45.0, 0.0), None
    for t_i, p_i in candidates:
        n = len(_in_plane_rows(table, t_i, p_i, tol)[0])
        off = 0.0 if azimuth is None else abs(_wrap180(2 * (p_i - azimuth))) / 2
        key = (n >= MIN_SLICE_SAMPLES, -round(off), n)
        if best_key is None or key > best_key:
            best, best_key = (float(t_i), float(p_i)), key
    return best, best_key[2] if best_key else 0, -best_key[1] if best_key else 0.0


def _rusinkiewicz(table):
    with _x64():
        return [np.degrees(np.asarray(v)) for v in
                _jitted("rusinkiewicz_from_vectors")(table.wi, table.wo)]


def _phi_window(phi, centre, width, period=180.0):
    """``|phi - centre| < width`` modulo ``period`` (degrees)."""
    d = (np.asarray(phi) - centre + 0.5 * period) % period - 0.5 * period
    return np.abs(d) < width


def _in_plane_slice(result, table, theta_i, phi_i, tol, azimuth):
    if theta_i is None:
        (theta_i, best_phi), _, off = _best_in_plane(table, tol, azimuth)
        if azimuth is not None and result.model.anisotropic and off > 22.5:
            # No plane of incidence near this azimuth: the samples near it instead.
            return _scattered_slice(result, table, azimuth)
        phi_i = best_phi if phi_i is None else phi_i
    phi_i = 0.0 if phi_i is None else float(phi_i)
    rows, x_data = _in_plane_rows(table, float(theta_i), phi_i, tol)
    if len(rows) < MIN_SLICE_SAMPLES:
        return _scattered_slice(result, table, azimuth)
    x = np.linspace(-89.0, 89.0, 179)
    wo = _direction(np.abs(x), np.where(x < 0, phi_i, phi_i + 180.0))
    wi = np.broadcast_to(_direction(theta_i, phi_i), wo.shape)
    return _Slice(x, wi, wo, rows, x_data, "signed theta_o (deg; specular side > 0)",
                  f"in-plane slice, theta_i = {theta_i:.3g} deg, phi_i = {phi_i:.3g} deg")


def _scattered_slice(result, table, azimuth):
    """Every sample (within 22.5 deg of ``azimuth`` in phi_h, anisotropic) against theta_h."""
    th_h, ph_h, _, _ = _rusinkiewicz(table)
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


def _half_difference_slice(result, table, theta_d, phi_d, phi_h, tol):
    th_h, ph_h, th_d, ph_d = _rusinkiewicz(table)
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
    with _x64():
        angles = np.broadcast_arrays(np.radians(x), math.radians(phi_h), math.radians(theta_d),
                                     math.radians(phi_d))
        wi, wo = (np.asarray(v) for v in _jitted("vectors_from_rusinkiewicz")(*angles))
    valid = (wi[:, 2] > 1e-6) & (wo[:, 2] > 1e-6)
    rows = np.flatnonzero(keep)
    title = (f"half/difference slice, theta_d = {theta_d:.3g}, phi_d = {phi_d:.3g}"
             + (f", phi_h = {phi_h:.3g}" if aniso else "")
             + f" deg\n(data within {tol:g} deg, phi_d within {2 * tol:g} deg)")
    return _Slice(x[valid], wi[valid], wo[valid], rows, th_h[rows], "theta_h (deg)", title)


def _draw_slice(axes, result, table, posterior, sl, chans, level, n_draws, seed):
    """Draw slice ``sl`` into ``axes = (main, residual or None, band or None)``."""
    ax, res_ax, band_ax = axes
    model = result.model
    params = _model_params(result)
    fitted = _eval(model, params, sl.wi, sl.wo)
    draws, source = _draws(result, posterior, n_draws, seed)
    lower, upper = _band(model, draws, sl.wi, sl.wo, level)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel_lo = 100 * (lower / fitted - 1)
        rel_hi = 100 * (upper / fitted - 1)
    width = float(np.nanmax(np.abs(np.concatenate([rel_lo[:, chans], rel_hi[:, chans]]))))
    at_data = _eval(model, params, table.wi[sl.rows], table.wo[sl.rows]) if len(sl.rows) else None
    from matplotlib.legend_handler import HandlerTuple

    handles, labels, res_values = [], [], []
    for c in chans:
        st = _channel_style(table.channels, c)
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
    path = _check_path(path, force)
    chans = _channels(table, channel)
    if ax is None:
        fig = _figure((7.6, 7.0))
        axes = tuple(fig.subplots(3, 1, sharex=True, height_ratios=(3, 1.3, 1.1)))
    else:
        fig, axes = ax.figure, (ax, None, None)
    if kind == "in-plane":
        sl = _in_plane_slice(result, table, theta_i, phi_i, tol, phi_h)
    else:
        sl = _half_difference_slice(result, table, theta_d, phi_d, phi_h, tol)
    _draw_slice(axes, result, table, posterior, sl, chans, level, n_draws, seed)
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


# ---------------------------------------------------------------------- anisotropy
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

    path = _check_path(path, force)
    if ax is None:
        fig = _figure((5.6, 4.8))
        ax = fig.add_subplot(1, 1, 1, projection="polar")
    else:
        fig = ax.figure
    params = _model_params(result)
    a_max = float(max(np.max(params.get(k, 0.0)) for k in ("alpha", "alpha_x", "alpha_y")
                      if k in params))
    if theta_h_max is None:
        theta_h_max = min(85.0, max(10.0, 2.5 * math.degrees(math.atan(a_max))))
    th = np.linspace(0.0, theta_h_max, 60)
    ph = np.linspace(-180.0, 180.0, 121)
    T, P = np.meshgrid(th, ph)
    with _x64():
        angles = np.broadcast_arrays(np.radians(T.ravel()), np.radians(P.ravel()),
                                     math.radians(theta_d), 0.5 * math.pi)
        wi, wo = (np.asarray(v) for v in _jitted("vectors_from_rusinkiewicz")(*angles))
    values = _eval(result.model, params, wi, wo)
    if channel is None:
        c = int(np.argmax(values.max(axis=0)))
    else:
        c = _channels(table, channel)[0] if table is not None else int(channel)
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
        th_h, ph_h, th_d, _ = _rusinkiewicz(table)
        keep = (np.abs(th_d - theta_d) < tol) & (th_h <= theta_h_max)
        if np.any(keep):
            ax.scatter(np.radians(ph_h[keep]), th_h[keep], c=np.maximum(table.values[keep, c],
                       norm.vmin), norm=norm, cmap="magma", s=14, edgecolors="k", lw=0.4)
    ax.set_ylim(0, theta_h_max)
    ax.tick_params(labelsize=7)
    ax.set_rlabel_position(200)
    name = table.channels[c] if table is not None else str(c)
    fig.colorbar(mesh, ax=ax, label=f"fitted BRDF {_CHANNEL_WORDS.get(name, name)} (1/sr)",
                 shrink=0.8, pad=0.1)
    tangent = (f"; cyan: the fitted tangent (rotation "
               f"{math.degrees(float(result.params['rotation'])):.1f} deg)"
               if result.model.anisotropic else "")
    ax.set_title(f"fit over the half vector (radius theta_h deg, angle phi_h), theta_d = "
                 f"{theta_d:g} deg\n" + ("dots: data" if table is not None else "") + tangent,
                 fontsize=8)
    _write(fig, path, force)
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
    path = _check_path(path, force)
    fig, ax = _axes(ax, (5.5, 4.2))
    fitted = _eval(result.model, _model_params(result), table.wi, table.wo)
    tiny = 1e-12 * max(float(np.max(table.values)), 1e-300)
    res = np.log(np.maximum(fitted, tiny)) - np.log(np.maximum(table.values, tiny))
    chans = _channels(table, channel)
    r = res[:, chans].mean(axis=1)
    if coords == "half-difference":
        th_h, _, th_d, _ = _rusinkiewicz(table)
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
def _measured_vs_fitted(ax, result, table):
    fitted = _eval(result.model, _model_params(result), table.wi, table.wo)
    for c in range(table.n_channels):
        st = _channel_style(table.channels, c)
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


def _slice_axes(fig, spec):
    """A slice's three stacked axes (main, data / fit, band / fit) in a grid cell."""
    sub = spec.subgridspec(3, 1, height_ratios=(3, 1.2, 1.0), hspace=0.05)
    main = fig.add_subplot(sub[0])
    return main, fig.add_subplot(sub[1], sharex=main), fig.add_subplot(sub[2], sharex=main)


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
    path = _check_path(path, force)
    m = result.model
    chans = _channels(table, None)
    common = dict(level=level, n_draws=n_draws, seed=0)
    if m.anisotropic:
        fig = _figure((19.0, 11.0))
        grid = fig.add_gridspec(2, 3)
        rot = float(np.degrees(result.params.get("rotation", 0.0)))
        for col, azimuth in enumerate((rot, rot + 90.0)):
            sl = _in_plane_slice(result, table, None, None, 2.5, azimuth)
            _draw_slice(_slice_axes(fig, grid[0, col]), result, table, posterior, sl, chans,
                        **common)
            sl = _half_difference_slice(result, table, None, None, azimuth, 2.5)
            _draw_slice(_slice_axes(fig, grid[1, col]), result, table, posterior, sl, chans,
                        **common)
        anisotropy_map(result, table, ax=fig.add_subplot(grid[0, 2], projection="polar"))
        residual_map(result, table, ax=fig.add_subplot(grid[1, 2]))
    else:
        fig = _figure((15.0, 11.0))
        grid = fig.add_gridspec(2, 2)
        sl = _in_plane_slice(result, table, None, None, 2.5, None)
        _draw_slice(_slice_axes(fig, grid[0, 0]), result, table, posterior, sl, chans, **common)
        sl = _half_difference_slice(result, table, None, None, None, 2.5)
        _draw_slice(_slice_axes(fig, grid[0, 1]), result, table, posterior, sl, chans, **common)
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
    _write(fig, path, force)
    return fig
