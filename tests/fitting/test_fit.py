"""Least-squares fitting (``microfit.fit``): recovery, coverage, convergence, fixed parameters.

The properties checked hold whatever the solver does inside: a noise-free table gives back
its truth; standard errors cover the truth at their nominal rate; a fit that has not moved
is never reported converged; repeated fits do not recompile.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import microfit
from microfit import cache as _compile
from microfit.fitting import lsq
from fit_cases import (
    RECOVERY_CASES,
    canonical_truth,
    entry,
    fit_quiet,
    free_entries,
    recovery_case,
    synth,
)

# --------------------------------------------------------------------------- recovery


def _assert_recovered(result, truth, tol):
    want = canonical_truth(truth)
    for name, value in want.items():
        got = np.asarray(result.params[name], np.float64)
        # eta and k are not bounded by 1 (gold's k ~ 2-3): tolerance relative to |value|.
        scale = np.maximum(1.0, np.abs(value)) if name in ("eta", "k") else 1.0
        err = np.max(np.abs(got - value) / scale)
        assert err <= tol, f"{name}: fitted {got}, truth {value} (error {err:.3g} > {tol})"


@pytest.mark.parametrize("case", list(RECOVERY_CASES))
def test_recovery_noise_free(case):
    """Noise-free synthetic tables: every parameter within 1e-6 of the (canonical) truth."""
    table, truth = recovery_case(case)
    result, caught = fit_quiet(table, truth.model)
    assert result.converged, result.diagnostics["message"]
    assert not caught, caught
    _assert_recovered(result, truth, 1e-6)
    assert result.diagnostics["residual_rms"] < 1e-6
    if truth.model.anisotropic:
        assert result.params["alpha_x"] >= result.params["alpha_y"]
        assert -math.pi / 2 < result.params["rotation"] <= math.pi / 2


def test_recovery_swapped_axes_is_the_same_brdf():
    """The canonical representative reported for alpha_x < alpha_y data is the same BRDF."""
    table, truth = recovery_case("ggx-aniso-swapped")
    result, _ = fit_quiet(table, truth.model)
    f_true = truth.eval(table.wi, table.wo)
    np.testing.assert_allclose(np.asarray(result.eval(table.wi, table.wo)), f_true,
                               rtol=1e-6)


# --------------------------------------------------------------------------- coverage


def test_coverage_of_standard_errors():
    """1 % log-normal noise, 10^4 samples, 20 seeds: truth within 1 and 2 standard errors.

    Nominal rates for a Gaussian estimator: 68.3 % and 95.4 %. With 20 seeds x 6 entries =
    120 (parameter, seed) pairs the binomial standard deviation of the 1-SE fraction is
    about 4 points, so the band (>= 55 %, >= 88 %) is about 3 standard deviations below the
    nominal rates. Both covariance paths run on the same fits' data: scaled by the
    residual variance (no sigma in the table) and absolute (the table's sigma column).
    """
    seeds = range(20)
    hits = {"scaled": [], "absolute": []}
    for seed in seeds:
        for kind in hits:
            table, truth = synth("brushed-aluminium", samples=10_000, seed=100 + seed,
                                 noise="lognormal:sigma=0.01", with_sigma=kind == "absolute")
            result, caught = fit_quiet(table, truth.model)
            assert result.converged, (seed, kind, result.diagnostics["message"])
            want = canonical_truth(truth)
            for label, value, err in free_entries(result):
                assert err > 0, (label, err)
                hits[kind].append(abs(value - entry(want, label)) / err)
    for kind, z in hits.items():
        z = np.asarray(z)
        within1, within2 = float(np.mean(z <= 1.0)), float(np.mean(z <= 2.0))
        print(f"coverage ({kind} covariance, {len(z)} pairs): "
              f"{100 * within1:.1f} % within 1 SE, {100 * within2:.1f} % within 2 SE")
        assert within1 >= 0.55, (kind, within1)
        assert within2 >= 0.88, (kind, within2)
        # Too-large standard errors would pass the bands trivially.
        assert within1 <= 0.85, (kind, within1)


# --------------------------------------------------------------------------- model mismatch


@pytest.mark.parametrize(
    "case, wrong",
    [
        ("beckmann-iso-diffuse", dict(ndf="ggx")),
        ("ggx-conductor", dict(fresnel="schlick")),
    ],
    ids=["beckmann-data-ggx-model", "conductor-data-schlick-model"],
)
def test_model_mismatch_shows_larger_residual(case, wrong):
    """A mismatched model converges, and its residual is larger than the matched model's.

    The Beckmann case has a Lambertian lobe: without one, Beckmann's exp(-tan^2/alpha^2)
    tails are ~1e-20 where GGX's are ~1e-3, and the log loss is dominated by those samples
    (a different test: what the log floor does to zero data).
    """
    table, truth = recovery_case(case, noise="lognormal:sigma=0.01", seed=7)
    config = {f: getattr(truth.model, f) for f in
              ("ndf", "anisotropic", "masking", "fresnel", "diffuse")}
    matched, _ = fit_quiet(table, truth.model)
    mismatched, _ = fit_quiet(table, microfit.Model(**dict(config, **wrong)))
    for result in (matched, mismatched):
        assert result.converged, result.diagnostics["message"]
    rms_matched = matched.diagnostics["residual_rms"]
    rms_wrong = mismatched.diagnostics["residual_rms"]
    print(f"{case}: residual RMS matched {rms_matched:.4g}, mismatched {rms_wrong:.4g}")
    # The matched model's log residuals are the noise itself (sigma = 0.01).
    assert rms_matched == pytest.approx(0.01, rel=0.1)
    # Conductor against Schlick differs by a few percent of F near grazing only: ~1.25x here.
    assert rms_wrong > 1.1 * rms_matched


# --------------------------------------------------------------------------- convergence guard


def test_false_convergence_is_caught():
    """A solver that stops at its start and says "successful" is not a converged fit.

    ``atol = 1e3`` makes the default solver's gradient test (``max |J^T r| <= atol``) true
    before its first step, so it returns its far starting point with result "successful"
    (``rtol = 1e3`` would stop it after one step); the fit's own check (a Gauss-Newton step
    at the solution, measured in standard errors) must catch it.
    """
    table, truth = recovery_case("ggx-iso", noise="lognormal:sigma=0.01", seed=3)
    far = {"alpha": 0.5, "f0": [0.3, 0.3, 0.3]}
    with pytest.warns(microfit.ConvergenceWarning, match="did not converge"):
        result = microfit.fit(table, truth.model, init=far, rtol=1e3, atol=1e3)
    assert result.converged is False
    assert result.diagnostics["converged"] is False
    assert result.diagnostics["solver_result"] == 0  # the solver itself claimed success
    assert result.params["alpha"] == pytest.approx(0.5, rel=1e-3)  # it did not move
    with pytest.raises(RuntimeError, match="did not converge"):
        microfit.fit(table, truth.model, init=far, rtol=1e3, atol=1e3, strict=True)


def test_converged_fit_from_the_same_far_start():
    """The same far start with the default tolerances does converge (the guard is not
    simply rejecting every fit from that start)."""
    table, truth = recovery_case("ggx-iso", noise="lognormal:sigma=0.01", seed=3)
    far = {"alpha": 0.5, "f0": [0.3, 0.3, 0.3]}
    result, caught = fit_quiet(table, truth.model, init=far)
    assert result.converged, result.diagnostics["message"]
    assert not caught


# --------------------------------------------------------------------------- fixed parameters


def test_fixed_parameter():
    """``fix={"f0": 0.04}``: f0 is held, has stderr 0 and is not in the covariance."""
    table, truth = recovery_case("ggx-iso-diffuse", noise="lognormal:sigma=0.01", seed=5)
    result, caught = fit_quiet(table, truth.model, fix={"f0": 0.04})
    assert result.converged, result.diagnostics["message"]
    np.testing.assert_array_equal(result.params["f0"], [0.04, 0.04, 0.04])
    np.testing.assert_array_equal(result.stderr["f0"], [0.0, 0.0, 0.0])
    assert "f0" in result.fixed
    assert not any(label.startswith("f0") for label in result.covariance_names)
    assert result.covariance_names == ("alpha", "diffuse_albedo[0]", "diffuse_albedo[1]",
                                       "diffuse_albedo[2]")
    assert result.covariance.shape == (4, 4)
    assert result.diagnostics["n_free"] == 4
    assert np.all(np.asarray(result.stderr["diffuse_albedo"]) > 0)
    # The truth has f0 = 0.04 exactly: the free parameters are still recovered.
    want = canonical_truth(truth)
    for label, value, err in free_entries(result):
        assert abs(value - entry(want, label)) < 5 * err, label


def test_fix_everything_raises():
    table, truth = recovery_case("ggx-iso")
    with pytest.raises(ValueError, match="every parameter is fixed"):
        microfit.fit(table, truth.model, fix={"alpha": 0.1, "f0": 0.5})


def test_fix_unknown_name_lists_the_valid_ones():
    table, truth = recovery_case("ggx-iso")
    with pytest.raises(ValueError, match="cannot fix 'alpha_x'") as info:
        microfit.fit(table, truth.model, fix={"alpha_x": 0.1})
    for name in truth.model.param_names:
        assert name in str(info.value)


# --------------------------------------------------------------------------- bounds


def test_parameter_at_bound():
    """Gold's red F0 is 1, on the bound: the fit converges in few steps and says so.

    With 1 % noise the red estimate lands on the bound for about half the seeds (the
    unconstrained estimate is above 1); seed 13 is one of them, which the test checks
    (the objective decreases towards the bound), so the premise cannot silently change.
    """
    table, truth = synth("gold", noise="lognormal:sigma=0.01", seed=13)
    assert truth.params["f0"][0] == 1.0
    result, caught = fit_quiet(table, truth.model)
    d = result.diagnostics
    params = result.model_params()
    inside = dict(params, f0=params["f0"].at[0].set(1.0 - 1e-4))
    assert _log_objective(result.model, params, table) < _log_objective(result.model, inside,
                                                                        table)
    assert result.converged, d["message"]
    assert not caught
    assert d["at_bound"] == ["f0[0]"]
    assert result.params["f0"][0] == pytest.approx(1.0, abs=1e-6)
    # "Quickly": no start runs into the step cap, each needs fewer than 100 steps (a
    # logistic transform, whose bound lies at infinity, walks towards it until max_steps;
    # the bounded transform reaches it at a finite point).
    # A further start still worse than the best after its probe is abandoned, unconverged.
    for start in d["starts"]:
        assert start["steps"] < 100, d["starts"]
        assert start["result"] == 0 or start["abandoned"], d["starts"]
    assert d["starts"][0]["result"] == 0
    want = canonical_truth(truth)
    for label, value, err in free_entries(result):
        if label != "f0[0]":
            assert abs(value - entry(want, label)) < 5 * err, label


def _log_objective(model, params, table):
    f = np.asarray(model.eval(params, table.wi, table.wo))
    return float(np.sum((np.log(f) - np.log(table.values)) ** 2))


# --------------------------------------------------------------------------- float32


def test_float32_agrees_with_float64():
    """``dtype="float32"`` fits the same table to within a tenth of a standard error.

    Justification: float32 carries ~7 significant digits, so each log residual is exact to
    ~1e-7 while the noise is 1e-2; the optimum of the float32 objective differs from the
    float64 one by ~1e-7 / sqrt(N) in log space, far below the standard error
    ~1e-2 / sqrt(N). What is left is the convergence criterion itself (the remaining
    Gauss-Newton step below 0.01 standard errors in each fit), so 0.1 standard errors is a
    safe bound that still means "the same answer".
    """
    table, truth = recovery_case("ggx-iso", noise="lognormal:sigma=0.01", seed=3)
    r64, _ = fit_quiet(table, truth.model)
    r32, caught = fit_quiet(table, truth.model, dtype="float32")
    assert r64.converged and r32.converged, r32.diagnostics["message"]
    assert r32.diagnostics["dtype"] == "float32"
    for (label, v64, e64), (_, v32, e32) in zip(free_entries(r64), free_entries(r32)):
        assert abs(v32 - v64) < 0.1 * e64, (label, v32, v64, e64)
        assert e32 == pytest.approx(e64, rel=1e-2), label


# --------------------------------------------------------------------------- compile once


def test_repeated_fits_do_not_recompile():
    """Same configuration and shapes: the second fit (even of other data) compiles nothing."""
    table, truth = recovery_case("ggx-iso", noise="lognormal:sigma=0.01", seed=3)
    other, _ = recovery_case("ggx-iso", noise="lognormal:sigma=0.01", seed=4)
    fit_quiet(table, truth.model)
    before = _compile.COMPILE_STATS["count"]
    result, _ = fit_quiet(table, truth.model)
    assert _compile.COMPILE_STATS["count"] == before
    assert result.diagnostics["compile_time_s"] == 0.0
    fit_quiet(other, truth.model)
    assert _compile.COMPILE_STATS["count"] == before


# --------------------------------------------------------------------------- batches
def test_fit_batch_matches_single_fits_and_does_not_recompile():
    """``fit_batch`` reaches the single-table optimum of every table (to 0.05 standard
    errors), all converged; a second batch of the same shape compiles nothing."""
    import jax

    from microfit.fitting.batch import fit_batch

    model = microfit.Model()
    rng = np.random.default_rng(5)
    tables = []
    for i in range(6):
        truth = model.params(alpha=float(rng.uniform(0.08, 0.4)),
                             f0=rng.uniform(0.05, 0.95, 3).tolist(), dtype=jax.numpy.float64)
        wi = _hemisphere(rng, 400)
        wo = _hemisphere(rng, 400)
        y = np.asarray(model.eval(truth, wi, wo)) * np.exp(0.01 * rng.standard_normal((400, 3)))
        tables.append(microfit.MeasurementTable.from_arrays(wi, wo, y))
    batch = fit_batch(tables, model, pool=4, chunk_steps=4)
    assert batch.converged.all() and batch.identifiable.all()
    for k, (table, item) in enumerate(zip(tables, batch.results())):
        single = microfit.fit(table, model)
        for name in ("alpha", "f0"):
            diff = np.abs(np.asarray(item.params[name]) - np.asarray(single.params[name]))
            assert np.all(diff < 0.05 * np.asarray(single.stderr[name])), name
        # The stacked record's verdict fields are the single fit's (the same optimum).
        assert batch.dof[k] == pytest.approx(single.diagnostics["identifiability"]["dof"],
                                             rel=1e-12)
        assert batch.objective[k] == pytest.approx(single.diagnostics["objective"], rel=1e-6)
    before = _compile.COMPILE_STATS["count"]
    fit_batch(tables[::-1], model, pool=4, chunk_steps=4)
    assert _compile.COMPILE_STATS["count"] == before


def _hemisphere(rng, n):
    """Uniform directions over the hemisphere above 3 degrees of elevation."""
    from microfit.frames import uniform_hemisphere

    return uniform_hemisphere(n, rng, min_elevation_deg=3.0)


def test_local_minimum_from_a_far_init_is_not_reported_converged():
    """From a far ``init`` the solver stops in a local minimum (chi2/dof ~ 365, found by
    ``microfit stress``); the grid start proves a better one exists, so the fit says it
    did not converge, and a near init still converges."""
    from microfit.tools.stress import truth_table

    model = microfit.Model(diffuse=True)
    truth = dict(alpha=0.36, f0=[0.04] * 3, diffuse_albedo=[0.05, 0.2, 0.5])
    table = truth_table(model, truth, "random", 1000, 272)
    with pytest.warns(microfit.ConvergenceWarning, match="local minimum"):
        far = microfit.fit(table, model, starts=1,
                           init=dict(alpha=0.002, f0=[0.5] * 3, diffuse_albedo=[0.9] * 3))
    assert not far.converged and far.diagnostics["residual_rms"] > 0.2
    near = microfit.fit(table, model, starts=1,
                        init=dict(alpha=0.3, f0=[0.05] * 3, diffuse_albedo=[0.1] * 3))
    assert near.converged and abs(float(near.params["alpha"]) - 0.36) < 0.01


#: Noise-free tables for the solver matrix: (model options, truth, rows, with sigma).
#: An RGB isotropic GGX table (relative covariance), and a one-channel Beckmann table with a
#: Lambertian lobe and a known sigma (absolute covariance, 3 free entries).
SOLVER_TABLES = {
    "ggx-rgb": (dict(), dict(alpha=0.2, f0=[0.9, 0.6, 0.3]), 600, False),
    "beckmann-diffuse-sigma": (dict(ndf="beckmann", diffuse=True),
                               dict(alpha=0.3, f0=[0.5], diffuse_albedo=[0.2]), 300, True),
}


@pytest.mark.parametrize("case", list(SOLVER_TABLES))
@pytest.mark.parametrize("solver", lsq.SOLVERS)
def test_every_solver_recovers_a_noise_free_table(solver, case):
    """Each selectable solver reaches the truth of each noise-free table (float64) and its
    result validates against the JSON Schema."""
    import json
    from pathlib import Path

    import jax
    import jsonschema

    from microfit.fitting.result import fit_to_dict
    from microfit.io.fit_json import fit_document_text

    options, params, n, with_sigma = SOLVER_TABLES[case]
    model = microfit.Model(**options)
    truth = model.params(**params, dtype=jax.numpy.float64)
    rng = np.random.default_rng(11)
    wi, wo = _hemisphere(rng, n), _hemisphere(rng, n)
    y = np.asarray(model.eval(truth, wi, wo))
    table = microfit.MeasurementTable.from_arrays(wi, wo, y, sigma=0.01 * y if with_sigma
                                                  else None)
    result = microfit.fit(table, model, solver=solver)
    assert result.converged, result.diagnostics["message"]
    assert result.diagnostics["solver"] == solver
    # Converged means within step_tol = 0.01 standard errors of the optimum (the truth here);
    # without sigma the noise-free standard errors vanish, so 1e-6 bounds the error.
    for name, value in params.items():
        got = np.asarray(result.params[name], np.float64)
        tol = np.maximum(1e-6, 0.05 * np.asarray(result.stderr[name], np.float64))
        assert np.all(np.abs(got - np.asarray(value)) < tol), (name, got, value, tol)
    schema = json.loads((Path(microfit.__file__).parent / "io" / "fit.schema.json").read_text())
    doc = json.loads(fit_document_text(fit_to_dict(result)))
    jsonschema.Draft202012Validator(schema).validate(doc)
    # The step cap is data for every solver (optimistix's too): another cap compiles nothing.
    before = _compile.COMPILE_STATS["count"]
    microfit.fit(table, model, solver=solver, max_steps=37)
    assert _compile.COMPILE_STATS["count"] == before, solver
