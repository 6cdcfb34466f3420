"""microfit.plot: every figure builds on an Agg canvas, shows what it claims (data on the slice
where the slice is, a band that can be seen, channels told apart, anisotropy in two azimuths
and a polar map, corner titles with their intervals), and is written atomically (an existing
file is kept unless force). matplotlib is a dependency of microfit: no skip."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import microfit
from data_synth.generate import synthesize
from microfit import ConvergenceWarning, MeasurementTable, Model, plot
from microfit.fitting import posterior as P

MODEL = Model()


@pytest.fixture(scope="module")
def fitted():
    # The table of tests/fitting/test_posterior.py (same shape: the compiled fit is reused).
    tb = synthesize("copper", geometry="goniometer", samples=400, noise="lognormal:sigma=0.03",
                    seed=11)
    table = MeasurementTable.from_arrays(tb.wi, tb.wo, tb.values, sigma=tb.sigma)
    result = microfit.fit(table, MODEL, coarse=None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        post = P.sample_posterior(table, MODEL, result, walkers=16, steps=400, progress=False)
    return table, result, post, tb.truth.params


def _png(tmp_path, fig, name):
    from matplotlib.figure import Figure

    assert isinstance(fig, Figure)
    path = tmp_path / name
    fig.savefig(path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return path


def _ink(fig, ax):
    """Fraction of the pixels inside ``ax`` that are not white (the drawing's coverage)."""
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())
    box = ax.get_window_extent()
    h = rgba.shape[0]
    y0, y1 = int(h - box.y1) + 2, int(h - box.y0) - 2
    x0, x1 = int(box.x0) + 2, int(box.x1) - 2
    patch = rgba[y0:y1, x0:x1, :3].astype(float)
    return float(np.mean(patch.sum(axis=2) < 3 * 245))


def test_corner_plot_titles_labels_and_truth(fitted, tmp_path):
    _, _, post, truth = fitted
    fig = plot.corner_plot(post, truth=truth)
    axes = [ax for ax in fig.axes if ax.get_visible()]
    p = len(post.labels)
    assert len(axes) == p * (p + 1) // 2
    # The truth line of alpha on the first diagonal panel.
    lines = [ln.get_xdata()[0] for ln in axes[0].get_lines()]
    assert any(np.isclose(x, float(truth["alpha"])) for x in lines)
    # corner.py's titles: median +(q84 - q50) -(q50 - q16), and R/G/B, not f0[0].
    title = axes[0].get_title()
    q16, q50, q84 = np.quantile(post.chain[:, 0], [0.16, 0.5, 0.84])
    assert title.startswith("alpha = $") and "^{+" in title and "_{-" in title
    up = float(title.split("^{+")[1].split("}")[0])
    assert up == pytest.approx(q84 - q50, rel=0.05, abs=1e-6)
    xlabels = [ax.get_xlabel() for ax in fig.axes if ax.get_visible() and ax.get_xlabel()]
    assert xlabels == ["alpha", "f0 R", "f0 G", "f0 B"]
    assert min(t.get_fontsize() for t in axes[-1].get_xticklabels()) >= 8
    _png(tmp_path, fig, "corner.png")
    # Rotation in degrees, with its unit.
    chain = np.column_stack([np.full(500, 0.3), np.random.default_rng(0).normal(0.5, 0.01, 500)])
    fig = plot.corner_plot(chain, labels=["alpha", "rotation"])
    diag = [ax for ax in fig.axes if ax.get_visible()][-1]
    assert diag.get_xlabel() == "rotation (deg)" and "28.6" in diag.get_title()
    with pytest.raises(ValueError, match="labels"):
        plot.corner_plot(post.chain, labels=["a"])


def test_slice_plot_band_is_visible_and_channels_distinct(fitted, tmp_path):
    table, result, post, _ = fitted
    fig = plot.slice_plot(result, table, post, kind="in-plane")
    top, res_ax, band_ax = fig.axes[:3]
    assert len(top.collections) == table.n_channels  # one 90 % band per channel
    fit_lines = [ln for ln in top.get_lines() if ln.get_linestyle() != "None"]
    data = [ln for ln in top.get_lines() if ln.get_linestyle() == "None"]
    assert len(fit_lines) == len(data) == 3
    # Distinct in colour, marker and line style (a grey material's channels still show).
    assert len({ln.get_color() for ln in fit_lines}) == 3
    assert len({ln.get_marker() for ln in data}) == 3
    assert {ln.get_linestyle() for ln in fit_lines} == {"-", "--"}  # solid, dashed, dotted
    assert all(len(ln.get_xdata()) > 3 for ln in data)  # in-plane samples of the goniometer
    # The band panel is scaled to the band: it covers a good part of the panel's height.
    lo, hi = band_ax.get_ylim()
    band = band_ax.collections[0].get_paths()[0].vertices[:, 1]
    assert (band.max() - band.min()) > 0.3 * (hi - lo)
    assert _ink(fig, band_ax) > 0.15
    # The legend sits beside the data, outside the panel.
    legend = top.get_legend()
    fig.canvas.draw()
    assert legend.get_window_extent().x0 >= top.get_window_extent().x1
    assert "posterior" in " ".join(t.get_text() for t in legend.get_texts())
    _png(tmp_path, fig, "slice.png")
    with pytest.raises(ValueError, match="kind"):
        plot.slice_plot(result, table, kind="polar")
    with pytest.raises(ValueError, match="channel"):
        plot.slice_plot(result, table, channel="x")


def test_half_difference_slice_shows_only_data_on_the_slice(fitted):
    """Data chosen in theta_d and phi_d lie on the curve: the residual panel shows the noise
    (3 %), not a misfit that is not there (selecting by theta_d alone put points 55-80 deg
    far above the curve)."""
    table, result, _, _ = fitted
    fig = plot.slice_plot(result, table, None, kind="half-difference", channel="g")
    top, res_ax, _ = fig.axes[:3]
    assert "Laplace" in " ".join(t.get_text() for t in top.get_legend().get_texts())
    residuals = np.concatenate([ln.get_ydata() for ln in res_ax.get_lines()
                                if ln.get_linestyle() == "None"])
    assert len(residuals) >= 5
    assert np.max(np.abs(residuals)) < 5 * 3.0 + 2.0  # per cent: within 5 sigma of the noise


def test_scattered_geometry_is_not_a_three_point_slice(fitted):
    table, result, _, _ = fitted
    tb = synthesize("copper", geometry="random", samples=300, noise="lognormal:sigma=0.03",
                    seed=2)
    scattered = MeasurementTable.from_arrays(tb.wi, tb.wo, tb.values)
    fig = plot.slice_plot(result, scattered, kind="in-plane")
    top = fig.axes[0]
    assert "no in-plane slice" in top.get_title()
    data = [ln for ln in top.get_lines() if ln.get_marker() in ("o", "s", "^")]
    assert min(len(ln.get_xdata()) for ln in data) == scattered.n_samples


def test_anisotropic_figure_two_azimuths_and_polar_map(tmp_path):
    tb = synthesize("brushed-aluminium", geometry="goniometer", samples=400,
                    noise="lognormal:sigma=0.02", seed=4)
    table = MeasurementTable.from_arrays(tb.wi, tb.wo, tb.values)
    result = microfit.fit(table, Model(anisotropic=True))
    fig = plot.fit_figure(result, table, n_draws=10)
    titles = [ax.get_title() for ax in fig.axes]
    # Two azimuths: along and across the tangent (planes of incidence where the table has
    # them, else the samples within 22.5 deg of that phi_h).
    top = [t for t in titles if t.startswith(("in-plane", "samples with phi_h"))]
    assert len(top) == 2 and top[0] != top[1]
    half = [t for t in titles if t.startswith("half/difference")]
    assert len({t.split("phi_h = ")[1].split(" ")[0] for t in half}) == 2
    polar = [ax for ax in fig.axes if ax.name == "polar"]
    assert len(polar) == 1 and polar[0].collections  # the map and the data
    # The map shows the anisotropy: the fit along the tangent and across it differ.
    fig = plot.anisotropy_map(result, table)
    mesh = fig.axes[0].collections[0].get_array().reshape(121, 60)
    rot = np.degrees(result.params["rotation"])
    phi = np.linspace(-180, 180, 121)
    along = mesh[np.argmin(np.abs(phi - rot)), 30]
    across = mesh[np.argmin(np.abs(phi - (rot + 90 if rot < 90 else rot - 90))), 30]
    assert along > 3 * across
    _png(tmp_path, fig, "anisotropy.png")


def test_residual_map_and_fit_figure_are_written_atomically(fitted, tmp_path):
    table, result, post, _ = fitted
    fig = plot.residual_map(result, table, coords="projected")
    _png(tmp_path, fig, "residuals.png")
    out = tmp_path / "fit.png"
    fig = plot.fit_figure(result, table, path=out, n_draws=20)
    assert len([ax for ax in fig.axes if ax.get_visible()]) >= 4
    first = out.read_bytes()
    assert first[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(FileExistsError, match="already exists"):
        plot.fit_figure(result, table, path=out, n_draws=20)
    assert out.read_bytes() == first
    plot.fit_figure(result, table, path=out, force=True, posterior=post, n_draws=20)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    svg = tmp_path / "fit.svg"
    plot.fit_figure(result, table, path=svg, n_draws=10)
    assert svg.read_text().lstrip().startswith("<?xml")
    with pytest.raises(FileNotFoundError):
        plot.fit_figure(result, table, path=tmp_path / "missing" / "fit.png")
