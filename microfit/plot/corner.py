"""Corner plot of a posterior: 1-D and 2-D marginals, corner.py titles.

References
----------
D. Foreman-Mackey, "corner.py: Scatterplot matrices in Python", JOSS 1(2), 24, 2016.
"""

from __future__ import annotations

import math

import numpy as np

from ..params import parse_label

from ._canvas import CHANNEL_WORDS, check_output, new_figure, save_figure

__all__ = ["corner_plot"]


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
        entry = parse_label(label)
        name, k = entry.name, entry.position
        if name not in truth:
            continue
        value = np.atleast_1d(np.asarray(truth[name], dtype=np.float64))
        out[i] = value[k] if value.size > k else value[0]
        if name == "rotation":
            out[i] += math.pi * np.round((centre[i] - out[i]) / math.pi)
    return out


def _axis_label(label, channels=("r", "g", "b")):
    """``"f0[1]"`` -> ``"f0 G"``; ``"rotation"`` -> ``"rotation (deg)"``."""
    name, i = parse_label(label)
    if name == "rotation":
        return "rotation (deg)"
    if i is not None:
        channel = channels[i] if i < len(channels) else str(i)
        return f"{name} {CHANNEL_WORDS.get(channel, channel)}"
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

    path = check_output(path, force)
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
        if parse_label(name).name == "rotation":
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
    fig = new_figure((size, size))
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
    save_figure(fig, path, force)
    return fig
