"""The lack-of-fit test on texels: ``fit_texels`` / ``fit-maps`` / ``fit_batch(engine="texels")``
judge each texel as ``microfit.fit`` judges a table (:mod:`microfit.solve.lackfit`), batched.

A synthetic capture of 16 x 16 isotropic GGX texels (32 light/view pairs, 2 % log-normal
noise, float64) whose columns 4-7 carry a smooth factor of the view elevation the model lacks
(``1 + 0.5 cos^2 theta_o``, the misfit of ``tests/fitting/test_batch_verdict.py``): those texels
are flagged far outside the noise and not converged, the others are not flagged beyond the
test's false-alarm rate.
"""

import json
import math

import jax
import numpy as np
import pytest

import microfit
from data_synth.capture import render_capture
from microfit.io.exr import read_exr_rows
from microfit.maps import Capture, SolverConfig, fit_texels
from microfit.solve import floor_eps
from microfit.solve.lackfit import (FAIL, FAIL_CODE, LACK_OF_FIT_P, LackRows, geometric_pairs,
                                    lack_of_fit)
from microfit.solve.lackfit_batch import lack_of_fit_batch, texel_pairs

pytestmark = pytest.mark.precision("float64")

SIZE = 16
MODEL = microfit.Model()
CONFIG = SolverConfig(MODEL, dtype="float64")


def _misfit_columns():
    cols = np.broadcast_to(np.arange(SIZE)[None, :], (SIZE, SIZE))
    return (cols >= 4) & (cols < 8)


@pytest.fixture(scope="module")
def capture():
    """``(pixels, lights, views, misfit (H, W))``."""
    base = render_capture(SIZE, anisotropic=False, diffuse=False, seed=3)
    region = _misfit_columns()
    factor = 1.0 + 0.5 * base.views[:, 2] ** 2
    pixels = np.where(region[None, :, :, None], base.pixels * factor[:, None, None, None],
                      base.pixels).astype(np.float32)
    return pixels, base.lights, base.views, region


@pytest.fixture(scope="module")
def texels(capture):
    pixels, lights, views, region = capture
    band = Capture.from_arrays(pixels, lights, views).read_rows(0, SIZE - 1)
    from microfit.cache import disable_persistent_cache, enable_persistent_cache

    # The suite's folder (a module fixture runs before the per-test cache fixture): this
    # program is test_maps_guard.py's too (its capture: the same configuration and shape).
    enable_persistent_cache()
    try:
        fit = jax.device_get(fit_texels(band.y, band.wi, band.wo, band.weight, config=CONFIG))
    finally:
        disable_persistent_cache()
    return band, fit, region.ravel()


def _hemisphere(rng, n):
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2]) + 0.1
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _assert_same(batched, k, scalar):
    got = batched.record(k)
    assert (got is None) == (scalar is None), (k, got, scalar)
    if scalar is None:
        return
    assert got["flag"] == scalar["flag"] and got["n_pairs"] == scalar["n_pairs"]
    for key in ("ratio", "p_value", "statistic", "residual_rms", "noise_rms"):
        assert got[key] == pytest.approx(scalar[key], rel=1e-12, abs=1e-300), key


def test_batched_test_is_the_scalar_one_per_table():
    """Tables with a geometry each (random directions; some on a coarse grid, with exact
    distance ties) and tables sharing one: the batched pairs are ``geometric_pairs``' and the
    verdict of every table is ``lack_of_fit``'s, including dropped samples, too few rows and
    exact duplicate rows (tested once)."""
    rng = np.random.default_rng(4)
    t, m = 40, 24
    wi = _hemisphere(rng, t * m).reshape(t, m, 3)
    wo = _hemisphere(rng, t * m).reshape(t, m, 3)
    wi[:10], wo[:10] = np.round(wi[:10] * 3) / 3, np.round(wo[:10] * 3) / 3  # ties
    first, second, valid = texel_pairs(wi, wo)
    for k in range(t):
        i, j = geometric_pairs(wi[k], wo[k])
        np.testing.assert_array_equal(first[k, valid[k]], i)
        np.testing.assert_array_equal(second[k, valid[k]], j)
    r = 0.02 * rng.standard_normal((t, m, 3))
    r[::2] += 0.1 * wo[::2, :, 2:3]  # a smooth misfit in every other table
    w = np.ones((t, m, 3))
    w[3, :8] = 0.0  # dropped samples
    w[5, 4:, :] = 0.2  # under the floor: too few pairs carry noise
    values = rng.random((t, m, 3))
    wi[7, 1], wo[7, 1], values[7, 1] = wi[7, 0], wo[7, 0], values[7, 0]  # an exact copy
    for geo in ("texel", "shared"):
        a, b = (wi, wo) if geo == "texel" else (wi[0], wo[0])
        out = lack_of_fit_batch(r, w, a, b, values)
        for k in range(t):
            rows = LackRows(r[k], w[k], a[k] if geo == "texel" else a,
                            b[k] if geo == "texel" else b, values[k])
            _assert_same(out, k, lack_of_fit(0.0, 0, 0.0, False, rows))
    assert np.any(out.flag == FAIL_CODE) and np.any(out.tested & (out.flag == 0))
    assert not lack_of_fit_batch(r[:, :12], w[:, :12], wi[:, :12], wo[:, :12]).tested.any()


def test_texels_the_model_lacks_are_flagged_and_not_converged(texels):
    """The misfit texels fail (far outside the noise) and are not converged, though the solver
    converged them; the others are flagged no more often than p < 1e-3 allows."""
    _, fit, misfit = texels
    lack = fit.lack_of_fit
    assert lack.tested.all()
    assert np.all(lack.flag[misfit] == FAIL_CODE) and np.all(lack.ratio[misfit] > 2)
    assert fit.solver_converged[misfit].all() and not fit.converged[misfit].any()
    clean = ~misfit
    # 192 clean texels at a false-alarm rate below 1e-3: 0.19 expected, P(>= 3) ~ 1e-3.
    assert np.sum(lack.flag[clean] != 0) <= 2
    assert fit.converged[clean].mean() > 0.98
    assert np.median(lack.ratio[clean]) == pytest.approx(1.0, abs=0.15)
    assert np.all(lack.p_value[clean] > LACK_OF_FIT_P / 10)


def test_lanes_verdict_is_the_scalar_test_on_their_residuals(texels):
    """For a handful of texels the lane engine's verdict equals ``lack_of_fit`` on residuals
    recomputed from the fitted parameters (``model.eval``, the log loss and its floor)."""
    band, fit, misfit = texels
    picks = np.r_[np.flatnonzero(misfit)[:3], np.flatnonzero(~misfit)[:3]]
    y = np.asarray(band.y[picks], np.float64)
    eps = floor_eps(y.max(axis=1))[:, None, :]
    params = {k: np.asarray(v)[picks] for k, v in fit.params.items()}
    with jax.enable_x64(True):
        f = np.asarray(jax.vmap(MODEL.eval, in_axes=(0, None, None))(params, band.wi, band.wo))
    r = np.log(f + eps) - np.log(y + eps)
    for n, k in enumerate(picks):
        rows = LackRows(r[n], y[n] / (y[n] + eps[n]), band.wi, band.wo, y[n])
        scalar = lack_of_fit(0.0, 0, 0.0, False, rows)
        got = fit.lack_of_fit.record(k)
        assert got["flag"] == scalar["flag"] and got["n_pairs"] == scalar["n_pairs"]
        assert got["ratio"] == pytest.approx(scalar["ratio"], rel=1e-6)


def test_fit_maps_writes_the_lack_of_fit_map(capture, texels, tmp_path, capsys):
    """``microfit fit-maps``: ``lack_of_fit.exr`` maps the ratio and flag, the converged mask
    honours a failure, maps.json's summary counts them and the command says it in one line;
    ``fit_batch(engine="texels")`` on the same texels as tables gives the same verdicts."""
    from microfit.cli import main

    pixels, lights, views, region = capture
    npz = tmp_path / "capture.npz"
    np.savez(npz, pixels=pixels, lights=lights, views=views)
    out = tmp_path / "maps"
    assert main(["fit-maps", str(npz), "--out-dir", str(out), "--dtype", "float64",
                 "--tile-texels", str(SIZE * SIZE)]) == 0
    printed = capsys.readouterr().out
    doc = json.loads((out / "maps.json").read_text())
    s = doc["summary"]
    assert doc["files"]["lack_of_fit"] == {"file": "lack_of_fit.exr",
                                           "channels": ["Y", "flag", "p_value"]}
    lack = read_exr_rows(out / "lack_of_fit.exr", ["Y", "flag", "p_value"], 0, SIZE - 1)
    conv = read_exr_rows(out / "masks.exr", ["converged"], 0, SIZE - 1)[..., 0]
    fails = lack[..., 1] == FAIL_CODE
    assert np.all(fails[region]) and not np.any(conv[fails])
    assert s["lack_of_fit_failures"] == int(fails.sum())
    assert s["lack_of_fit_warnings"] == int(np.sum(lack[..., 1] == 1))
    assert s["lack_of_fit_tested"] == SIZE * SIZE and s["converged"] == int(conv.sum())
    _, fit, _ = texels
    np.testing.assert_allclose(lack[..., 0].ravel(), fit.lack_of_fit.ratio, rtol=1e-6)
    line = [x for x in printed.splitlines() if "lack of fit" in x]
    assert len(line) == 1 and f"{s['lack_of_fit_failures']} texels far outside" in line[0]

    band = Capture.from_arrays(pixels, lights, views).read_rows(0, SIZE - 1)
    tables = [microfit.MeasurementTable.from_arrays(band.wi, band.wo, band.y[k])
              for k in range(SIZE * SIZE)]
    batch = microfit.fit_batch(tables, MODEL, engine="texels")
    flat = region.ravel()
    assert not batch.converged[flat].any() and batch.converged[~flat].mean() > 0.98
    results = batch.results()
    for k in (int(np.flatnonzero(flat)[0]), int(np.flatnonzero(~flat)[0])):
        got = results[k].diagnostics["lack_of_fit"]
        want = fit.lack_of_fit.record(k)
        assert got["flag"] == want["flag"] and got["ratio"] == pytest.approx(want["ratio"])
    assert results[int(np.flatnonzero(flat)[0])].diagnostics["message"].startswith(
        "lack of fit")
    assert math.isfinite(results[0].diagnostics["lack_of_fit"]["p_value"])
    assert results[int(np.flatnonzero(flat)[0])].diagnostics["lack_of_fit"]["flag"] == FAIL


def test_a_geometry_per_texel_is_tested_when_asked(texels):
    """The same texels given one geometry each (copies of the shared one): by default not
    tested (their pairing costs 2-5x the solve, run_lanes' docstring), and with
    ``lack_of_fit=True`` the same test as with the shared geometry; the solutions the same."""
    band, shared, _ = texels
    n = band.y.shape[0]
    wi = np.ascontiguousarray(np.broadcast_to(band.wi, (n,) + band.wi.shape))
    wo = np.ascontiguousarray(np.broadcast_to(band.wo, (n,) + band.wo.shape))
    skipped = jax.device_get(fit_texels(band.y, wi, wo, band.weight, config=CONFIG))
    assert not skipped.lack_of_fit.tested.any()
    np.testing.assert_array_equal(skipped.converged, shared.solver_converged)
    asked = jax.device_get(fit_texels(band.y, wi, wo, band.weight, config=CONFIG,
                                      lack_of_fit=True))
    np.testing.assert_array_equal(asked.lack_of_fit.flag, shared.lack_of_fit.flag)
    np.testing.assert_allclose(asked.lack_of_fit.ratio, shared.lack_of_fit.ratio, rtol=1e-12)
    np.testing.assert_array_equal(asked.converged, shared.converged)
