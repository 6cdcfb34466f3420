"""``fit_batch`` on the texel engine of :mod:`microfit.maps` (``engine="auto"``/``"texels"``).

Properties: the routed batch reaches the general engine's optimum (within a small fraction of
a standard error, with the same standard errors) and recovers the truth as calibrated
(z-scores over many tables); its batched assessment is :func:`assess`'s, table by table;
batches the texel engine does not serve fall back and say why; a second call with the same
shapes compiles nothing.
"""

import jax
import numpy as np
import pytest

import microfit
from microfit import cache as _compile
from microfit.fitting.internals import (assess_one, assess_stacked, fit_texel_batch, layout_for,
                                        linearise_stacked, stack_tables, unsupported)

MODEL = microfit.Model()
N_TABLES, N_ROWS, NOISE = 128, 64, 0.05


def _tables(seed, model=MODEL, n=N_TABLES):
    """``n`` tables of ``N_ROWS`` random light/view pairs each (own geometry), log-normal
    noise of ``NOISE``, alpha log-uniform in [0.08, 0.5], F0 uniform in [0.1, 0.9]."""
    from microfit.frames import uniform_hemisphere

    rng = np.random.default_rng(seed)
    wi = uniform_hemisphere(n * N_ROWS, rng, min_elevation_deg=5.0).reshape(n, N_ROWS, 3)
    wo = uniform_hemisphere(n * N_ROWS, rng, min_elevation_deg=5.0).reshape(n, N_ROWS, 3)
    truth = {"alpha": np.exp(rng.uniform(np.log(0.08), np.log(0.5), n)),
             "f0": rng.uniform(0.1, 0.9, (n, 3))}
    with jax.enable_x64(True):
        f = np.asarray(jax.vmap(model.eval)(truth, wi, wo))
    y = f * np.exp(NOISE * rng.standard_normal(f.shape))
    tables = [microfit.MeasurementTable.from_arrays(wi[i], wo[i], y[i]) for i in range(n)]
    return tables, truth


@pytest.fixture(scope="module")
def fits():
    tables, truth = _tables(0)
    auto = microfit.fit_batch(tables, MODEL)
    general = microfit.fit_batch(tables, MODEL, engine="general")
    return tables, truth, auto, general


def test_routed_batch_reaches_the_general_engines_optimum(fits):
    """Same fields, same parameters (within 0.05 standard errors), same standard errors
    (within 1 %) and covariance, every table converged."""
    tables, _, auto, general = fits
    assert auto.diagnostics["engine"] == "texels" and auto.diagnostics["engine_reason"] is None
    assert general.diagnostics["engine"] == "general"
    assert list(auto.params) == list(general.params)
    assert list(auto.stderr) == list(general.stderr)
    assert auto.converged.all() and general.converged.all()
    assert len(auto) == len(general) == len(tables)
    for name in general.params:
        a, g = np.asarray(auto.params[name]), np.asarray(general.params[name])
        se = np.asarray(general.stderr[name])
        assert a.shape == g.shape, name
        assert np.all(np.abs(a - g) < 0.05 * se), name
        np.testing.assert_allclose(auto.stderr[name], se, rtol=0.01, err_msg=name)
    items, ref = auto.results(), general.results()
    for item, r in zip(items, ref):
        assert set(r.diagnostics) <= set(item.diagnostics)
        assert item.covariance_names == r.covariance_names
        assert item.diagnostics["engine"] in ("texels", "general")
        assert item.diagnostics["dtype"] == "float64"
        sd = np.sqrt(np.diag(r.covariance))
        np.testing.assert_allclose(item.covariance / np.outer(sd, sd),
                                   r.covariance / np.outer(sd, sd), atol=0.02)
    # The stacked arrays are the per-table results.
    for k in (0, len(tables) - 1):
        for name, value in items[k].params.items():
            np.testing.assert_array_equal(auto.params[name][k], value)


def test_routed_batch_recovers_the_truth_calibrated(fits):
    """Parameters within a few standard errors of the truth, and about 95 % of the z-scores
    (alpha and every F0 channel, over the tables) below 2."""
    _, truth, auto, _ = fits
    z = np.concatenate([((auto.params["alpha"] - truth["alpha"]) / auto.stderr["alpha"]),
                        ((auto.params["f0"] - truth["f0"]) / auto.stderr["f0"]).ravel()])
    assert np.all(np.abs(z) < 5)
    assert 0.90 <= np.mean(np.abs(z) < 2) <= 0.99
    assert np.median(np.abs(auto.params["alpha"] / truth["alpha"] - 1)) < 0.02


def test_batched_assessment_is_assess_table_by_table(fits):
    """The numpy assessment of the whole stack gives :func:`assess`'s verdict, rank and
    covariance for every table: at the engine's solutions (converged) and at solutions
    moved off them (every other table's alpha by 15 %, many standard errors: not
    converged). The texel engine's own unconverged lanes are assessed as they are."""
    tables = fits[0]
    layout = layout_for(MODEL, {}, 3)
    stacked = stack_tables(tables)
    batch = fit_texel_batch(stacked, MODEL, dtype="float64", step_tol=0.01).batch
    values = dict(batch.values)
    values["alpha"] = values["alpha"] * np.where(np.arange(len(tables)) % 2 == 0, 1.15, 1.0)
    moved = linearise_stacked(stacked, MODEL, values, np.dtype("float64"), codes=batch.codes,
                              steps=batch.steps)
    verdicts = []
    for b in (batch, moved):
        check = assess_stacked(b, stacked.values, layout, 0.01, np.zeros(len(tables), bool))
        for k in range(0, len(tables), 4):
            one, cov = assess_one(b, k, tables[k], layout, 0.01)
            assert bool(check.converged[k]) == one.converged, (k, one.message)
            assert int(check.rank[k]) == one.rank
            np.testing.assert_allclose(check.cov[k], cov, rtol=1e-8, atol=0)
            verdicts.append(one.converged)
    n = len(range(0, len(tables), 4))
    assert sum(verdicts[:n]) >= 0.9 * n and not any(verdicts[n:])


def test_unsupported_batches_fall_back_and_say_why(fits):
    tables = fits[0]
    # The same general programs as the fixture's (only the floor's value differs).
    out = microfit.fit_batch(tables, MODEL, log_floor=1e-7)
    assert out.diagnostics["engine"] == "general"
    assert "log_floor" in out.diagnostics["engine_reason"]
    assert out.results()[0].diagnostics["engine"] == "general"
    first = tables[:2]
    sigma = [microfit.MeasurementTable.from_arrays(t.wi, t.wo, t.values,
                                                   sigma=0.05 * t.values) for t in first]
    weight = [microfit.MeasurementTable.from_arrays(t.wi, t.wo, t.values,
                                                    weight=np.full(t.n_samples, 2.0))
              for t in first]
    cases = [
        (first, MODEL, dict(loss="relative"), "loss"),
        (first, MODEL, dict(fix={"f0": 0.5}), "fixed"),
        (first, MODEL, dict(solver="bfgs"), "solver"),
        (sigma, MODEL, {}, "sigma"),
        (weight, MODEL, {}, "weights"),
        (first, microfit.Model(fresnel="conductor"), {}, "fresnel"),
        (first, microfit.Model(multiscatter=True), {}, "multiscatter"),
    ]
    for tabs, model, options, word in cases:
        reason = unsupported(tabs, model, options.get("loss", "log"), options.get("fix"),
                             options.get("solver", "lm"), None)
        assert reason is not None and word in reason, (word, reason)
        with pytest.raises(ValueError, match="engine='texels' cannot fit this batch"):
            microfit.fit_batch(tabs, model, engine="texels", **options)
    assert unsupported(first, MODEL, "log", None, "lm", None) is None
    with pytest.raises(ValueError, match="unknown engine"):
        microfit.fit_batch(first, MODEL, engine="fast")


def test_second_call_with_the_same_shapes_compiles_nothing(fits):
    """No XLA compilation (jax's own compile events, and microfit's counter) in a second
    routed call: the same tables in another order, then other data of the same shapes."""
    tables = fits[0]
    events = []

    def listen(event, duration, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        before = _compile.COMPILE_STATS["count"]
        again = microfit.fit_batch(tables[::-1], MODEL)
        other, _ = _tables(1)
        microfit.fit_batch(other, MODEL, engine="texels")
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert again.diagnostics["engine"] == "texels"
    assert events == []
    assert _compile.COMPILE_STATS["count"] == before

