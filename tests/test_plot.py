"""microfit.plot: every figure builds on an Agg canvas, shows what it claims, and is written
atomically (an existing file is kept unless force)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("matplotlib")

import microfit  # noqa: E402
from data_synth.generate import synthesize  # noqa: E402
from microfit import MeasurementTable, Model, plot  # noqa: E402
from microfit.fitting import posterior as P  # noqa: E402
from microfit.fitting.lsq import ConvergenceWarning  # noqa: E402

MODEL = Model()


@pytest.fixture(scope="module")
def fitted():
    # The table of tests/test_posterior.py (same shape: the compiled fit is reused).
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


def test_corner_plot_marks_the_truth(fitted, tmp_path):
    _, _, post, truth = fitted
    fig = plot.corner_plot(post, truth=truth)
    axes = [ax for ax in fig.axes if ax.get_visible()]
    p = len(post.labels)
    assert len(axes) == p * (p + 1) // 2
    # The truth line of alpha on the first diagonal panel.
    lines = [ln.get_xdata()[0] for ln in axes[0].get_lines()]
    assert any(np.isclose(x, float(truth["alpha"])) for x in lines)
    _png(tmp_path, fig, "corner.png")
    with pytest.raises(ValueError, match="labels"):
        plot.corner_plot(post.chain, labels=["a"])


def test_slice_plot_band_contains_the_fit(fitted, tmp_path):
    table, result, post, _ = fitted
    fig = plot.slice_plot(result, table, post, kind="in-plane")
    top = fig.axes[0]
    bands = [c for c in top.collections]
    assert len(bands) == table.n_channels  # one 90 % band per channel
    fit_line = [ln for ln in top.get_lines() if ln.get_label().startswith("fit")][0]
    x, y = fit_line.get_data()
    path = bands[0].get_paths()[0].vertices  # band polygon of the red channel
    assert np.all(y > 0) and len(x) > 100
    assert path[:, 1].min() <= y.min() * 1.01 and path[:, 1].max() >= y.max() * 0.99
    data = [ln for ln in top.get_lines() if ln.get_label() == "data"]
    assert data and len(data[0].get_xdata()) > 3  # in-plane samples of the goniometer
    _png(tmp_path, fig, "slice.png")
    fig = plot.slice_plot(result, table, None, kind="half-difference", theta_d=30.0,
                          channel="g")
    assert "Laplace" in fig.axes[0].get_legend().get_texts()[0].get_text()
    with pytest.raises(ValueError, match="kind"):
        plot.slice_plot(result, table, kind="polar")
    with pytest.raises(ValueError, match="channel"):
        plot.slice_plot(result, table, channel="x")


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
