"""Posterior sampling (microfit.fitting.posterior): wiring, likelihood, convergence, resume,
calibration against known truth, export.

The cases are in posterior_cases.py; the log-probability's structure is tested in
test_logprob.py, the run loop on a known Gaussian and the walker start in test_ensemble.py.
The sampling runs are small; the long runs are in
benchmarks/bench_posterior.py (results in benchmarks/results/posterior.md): the calibration
over 100 tables (50 per case), the known Gaussian to 6,000 steps for every moves, and the
time to a converged chain on a 10^4-row anisotropic table.
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

import microfit
import microfit.fitting
from microfit import MeasurementTable
from microfit.fitting import FitResult
from microfit.fitting import posterior as P
from microfit.fitting.lsq import ConvergenceWarning
from helpers import loaded_packages
from posterior_cases import MODEL, copper, quiet_sample, synthetic  # noqa: F401 (a fixture)


@pytest.fixture(scope="module")
def copper_post(copper):
    table, _, result = copper
    return P.sample_posterior(table, MODEL, result, walkers=16, steps=3000, seed=1,
                              progress=False)


# ---------------------------------------------------------------------- the wiring
def test_one_compilation_one_call_per_half_ensemble(copper):
    table, _, result = copper
    before = P.COMPILE_STATS["count"]
    post = quiet_sample(table, MODEL, result, walkers=12, steps=40, seed=0, moves="de")
    assert P.COMPILE_STATS["count"] == before + 1
    assert microfit.fitting.persistent_cache_dir() is None  # nothing loaded from disk here
    # One call places the initial ensemble, then emcee calls once per half ensemble per
    # step: all walkers of a half in one vectorised call, no per-walker loop.
    assert post.log_prob.calls == 1 + 2 * 40
    # Another run of the same configuration and shape (other seed, other length, other
    # moves): no new compilation. The Laplace move proposes for all walkers at once: one
    # call (two blocks of the one compiled size) per such step, two per DE step.
    mixed = quiet_sample(table, MODEL, result, walkers=12, steps=25, seed=5)
    assert P.COMPILE_STATS["count"] == before + 1
    assert 1 + 25 < mixed.log_prob.calls < 1 + 2 * 25
    assert mixed.diagnostics["moves"] == "laplace-de"


def test_log_probability_is_the_fit_objective(copper):
    """With the table's sigma and uniform priors, log p = -(N C / 2) * the lsq objective,
    compared along the profile of alpha (F0 fitted for each fixed alpha)."""
    table, _, result = copper
    post = quiet_sample(table, MODEL, result, walkers=8, steps=2)
    rows, obj = [], []
    for alpha in (0.118, 0.1225, 0.13):
        profile = microfit.fit(table, MODEL, fix={"alpha": alpha}, coarse=None)
        rows.append(np.r_[alpha, profile.params["f0"]])
        obj.append(profile.diagnostics["objective"])
    logp = post.log_prob(np.array(rows))
    obj = np.array(obj)
    n_res = table.n_samples * table.n_channels
    np.testing.assert_allclose(logp - logp[0], -0.5 * n_res * (obj - obj[0]), rtol=1e-7,
                               atol=1e-6)
    # Outside the bounds: -inf (never NaN, which emcee rejects).
    out = post.log_prob(np.array([[1.2, 0.9, 0.6, 0.5], [0.1, -0.1, 0.6, 0.5],
                                  [np.nan, 0.9, 0.6, 0.5]]))
    assert np.all(out == -np.inf)


# ---------------------------------------------------------------------- results
def test_summary_matches_the_laplace_approximation(copper, copper_post):
    table, truth, result = copper
    post = copper_post
    assert post.converged, post.diagnostics["warnings"]
    assert set(post.summary) == {"alpha", "alpha_x", "alpha_y", "roughness", "f0"}
    for name in ("alpha", "f0"):
        s = post.summary[name]
        for key in ("median", "mean", "std", "q05", "q16", "q84", "q95"):
            assert np.shape(s[key]) == np.shape(result.params[name])
        assert np.all(np.array(s["q05"]) < s["q16"]) and np.all(np.array(s["q16"]) < s["median"])
        assert np.all(np.array(s["median"]) < s["q84"]) and np.all(np.array(s["q84"]) < s["q95"])
        # Many samples, a near-Gaussian posterior: Laplace and MCMC agree.
        np.testing.assert_allclose(s["median"], result.params[name], atol=0,
                                   rtol=0.3 * np.max(result.stderr[name] / result.params[name]))
        np.testing.assert_allclose(s["std"], result.stderr[name], rtol=0.2)
    assert post.summary["alpha_x"] == post.summary["alpha"]
    np.testing.assert_allclose(post.summary["roughness"]["median"],
                               math.sqrt(post.summary["alpha"]["median"]), rtol=1e-3)
    d = post.diagnostics
    json.dumps(d, allow_nan=True)  # JSON-able
    assert d["n_steps"] > 50 * d["tau_max"] and d["burn_in"] >= 2 * d["tau_max"]
    assert 0.2 < d["acceptance_fraction"] < 0.8
    assert set(d["tau"]) == set(post.labels) == {"alpha", "f0[0]", "f0[1]", "f0[2]"}
    assert post.chain.shape[1] == 4 and len(post.chain) == d["n_samples"]
    lo, hi = post.interval("alpha", 0.9)
    assert lo == pytest.approx(post.summary["alpha"]["q05"])
    assert hi == pytest.approx(post.summary["alpha"]["q95"])


def test_unconverged_chain_warns_and_says_so(copper):
    table, _, result = copper
    with pytest.warns(ConvergenceWarning, match="not converged"):
        post = P.sample_posterior(table, MODEL, result, walkers=8, steps=60, progress=False)
    assert not post.converged
    assert any("not converged" in w for w in post.diagnostics["warnings"])


def test_json_export_with_posterior_validates(copper, copper_post, tmp_path):
    jsonschema = pytest.importorskip("jsonschema")
    from microfit.io.fit_json import SCHEMA_PATH

    table, _, result = copper
    result.posterior = copper_post.summary
    result.diagnostics["posterior"] = copper_post.diagnostics
    try:
        path = tmp_path / "fit.json"
        result.to_json(path)
        doc = json.loads(path.read_text())
        jsonschema.validate(doc, json.loads(SCHEMA_PATH.read_text()))
        assert doc["parameters"]["alpha"]["posterior"]["q95"] == copper_post.summary["alpha"]["q95"]
        assert len(doc["parameters"]["f0"]["posterior"]["median"]) == 3
        back = microfit.load_fit(path)
        assert back.posterior["f0"]["q05"] == copper_post.summary["f0"]["q05"]
    finally:
        result.posterior = None
        result.diagnostics.pop("posterior", None)


# ---------------------------------------------------------------------- resume
def test_resume_after_an_interruption_loses_no_steps(copper, tmp_path, monkeypatch):
    table, _, result = copper
    # tau_factor: never converged, so every run goes to its step cap.
    kwargs = dict(walkers=8, seed=4, progress=False, check_every=10, save_every=1e9,
                  tau_factor=1000.0)
    reference = quiet_sample(table, MODEL, result, steps=150, **kwargs)

    path = tmp_path / "chain.npz"
    batched = type(reference.log_prob)  # the class of emcee's log_prob_fn
    original = batched.__call__
    calls = {"n": 0}

    def interrupting(self, coords):
        calls["n"] += 1
        if calls["n"] > 90:  # in the middle of a step, about step 60
            raise KeyboardInterrupt
        return original(self, coords)

    monkeypatch.setattr(batched, "__call__", interrupting)
    with pytest.raises(KeyboardInterrupt):
        quiet_sample(table, MODEL, result, steps=150, chain_path=path, **kwargs)
    monkeypatch.setattr(batched, "__call__", original)
    with np.load(path) as saved:  # every complete step was written
        done = len(saved["chain"])
        assert 40 < done < 90 and saved["chain"].shape[1:] == (8, 4)
        np.testing.assert_array_equal(saved["chain"], reference.full_chain[:done])

    resumed = quiet_sample(table, MODEL, result, steps=150, chain_path=path, **kwargs)
    assert resumed.diagnostics["n_steps_resumed"] == done
    assert resumed.diagnostics["n_steps"] == 150
    # Bit for bit the chain of the uninterrupted run.
    np.testing.assert_array_equal(resumed.full_chain, reference.full_chain)
    np.testing.assert_array_equal(resumed.log_probs, reference.log_probs)

    # A larger step cap extends the saved chain: total = old + new.
    longer = quiet_sample(table, MODEL, result, steps=180, chain_path=path, **kwargs)
    assert longer.diagnostics["n_steps_resumed"] == 150
    assert longer.diagnostics["n_steps"] == 180
    np.testing.assert_array_equal(longer.full_chain[:150], reference.full_chain)


def test_a_chain_of_another_problem_is_not_resumed(copper, tmp_path):
    table, _, result = copper
    path = tmp_path / "chain.npz"
    quiet_sample(table, MODEL, result, walkers=8, steps=20, chain_path=path)
    with pytest.raises(ValueError, match="different problem.*walkers"):
        quiet_sample(table, MODEL, result, walkers=10, steps=20, chain_path=path)
    with pytest.raises(ValueError, match="different problem.*priors"):
        quiet_sample(table, MODEL, result, walkers=8, steps=20, chain_path=path,
                     prior={"alpha": "log-uniform"})
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.npz"):
        quiet_sample(table, MODEL, result, walkers=8, steps=20, chain_path=tmp_path / "junk.npz")
    # A chain file cut in half (a copy interrupted, a full disk): one error naming the file.
    cut = tmp_path / "cut.npz"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"cut\.npz: not a readable .* \(damaged or cut short"):
        quiet_sample(table, MODEL, result, walkers=8, steps=20, chain_path=cut)


# ---------------------------------------------------------------------- likelihoods, priors
def test_nuisance_sigma_recovers_the_noise_level():
    table, truth = synthetic(seed=5, sigma=False)
    result = microfit.fit(table, MODEL, coarse=None)
    post = quiet_sample(table, MODEL, result, walkers=16, steps=1000, seed=2)
    assert post.diagnostics["sigma"] == "nuisance"
    assert post.labels[-1] == "sigma"
    s = post.diagnostics["nuisance"]["sigma"]
    # The log-space noise of the table is 0.03; its estimate from 1,200 residuals is good
    # to a few per cent.
    assert s["q05"] < 0.03 < s["q95"]
    assert s["median"] == pytest.approx(0.03, rel=0.1)
    assert "sigma" not in post.summary  # the JSON's parameters are the model's
    lo, hi = post.interval("alpha", 0.99)
    assert lo < truth["alpha"] < hi


def test_student_t_resists_outliers(copper):
    table, truth = synthetic(seed=8, noise="lognormal:sigma=0.03+outliers:fraction=0.05")
    with warnings.catch_warnings():  # log loss: pulled by the outliers, a lack of fit
        warnings.simplefilter("ignore", ConvergenceWarning)
        result = microfit.fit(table, MODEL, coarse=None)
    post = quiet_sample(table, MODEL, result, walkers=16, steps=1000, seed=3,
                        likelihood="student-t")
    lo, hi = post.interval("alpha", 0.99)
    assert lo < truth["alpha"] < hi
    gauss = quiet_sample(table, MODEL, result, walkers=16, steps=500, seed=3)
    # The Gaussian likelihood (with the table's sigma) is pulled by the outliers: its
    # estimate is further from the truth, in posterior standard deviations.
    z_t = abs(post.summary["alpha"]["median"] - truth["alpha"]) / post.summary["alpha"]["std"]
    z_g = abs(gauss.summary["alpha"]["median"] - truth["alpha"]) / gauss.summary["alpha"]["std"]
    assert z_t < z_g
    # A fit with the robust loss gets the Student-t likelihood (of the log residual) by
    # default.
    table, _, fit = copper
    robust = FitResult(model=MODEL, params=fit.params, stderr=fit.stderr,
                       covariance=fit.covariance, covariance_names=fit.covariance_names,
                       diagnostics=dict(fit.diagnostics, loss="robust"), data=fit.data)
    d = quiet_sample(table, MODEL, robust, walkers=8, steps=2).diagnostics
    assert (d["likelihood"], d["loss"]) == ("student-t", "log")


def test_priors(copper):
    table, _, result = copper
    post = quiet_sample(table, MODEL, result, walkers=16, steps=600, seed=1,
                        prior={"f0": ("normal", [0.9, 0.6, 0.5], 1e-3),
                               "alpha": "log-uniform"})
    med = np.array(post.summary["f0"]["median"])
    # A prior 3x narrower than the likelihood dominates the estimate.
    assert np.all(np.abs(med - [0.9, 0.6, 0.5]) < np.abs(result.params["f0"] - [0.9, 0.6, 0.5]))
    assert post.diagnostics["priors"]["alpha"]["kind"] == "log-uniform"
    narrow = quiet_sample(table, MODEL, result, walkers=16, steps=200,
                          prior={"alpha": ("uniform", 0.05, result.params["alpha"])})
    assert narrow.chain[:, 0].max() <= result.params["alpha"]
    for bad, match in (({"beta": "uniform"}, "not a free parameter"),
                       ({"alpha": "flat"}, "unknown kind"),
                       ({"alpha": ("uniform", 0.5, 0.1)}, "below upper"),
                       ({"alpha": ("uniform", 0.0, 2.0)}, "exceeds"),
                       ({"f0": ("normal", 0.5, -1.0)}, "sd must be positive"),
                       ({"f0": ("normal", [0.5, 0.5], 0.1)}, "3 values")):
        with pytest.raises(ValueError, match=match):
            quiet_sample(table, MODEL, result, walkers=8, steps=5, prior=bad)


def test_fixed_parameters_and_argument_checks(copper):
    table, _, result = copper
    # The fit of alpha alone, F0 held at the full fit's value (built by hand: no new fit).
    f0 = np.asarray(result.params["f0"])
    fixed_fit = FitResult(
        model=MODEL, params=dict(result.params, f0=f0), stderr=dict(result.stderr),
        covariance=result.covariance[:1, :1], covariance_names=("alpha",), fixed=("f0",),
        diagnostics=dict(result.diagnostics), data=dict(result.data))
    post = quiet_sample(table, MODEL, fixed_fit, walkers=4, steps=50)
    assert post.labels == ("alpha",) and "f0" not in post.summary
    np.testing.assert_array_equal(post.param_draws(3)[0]["f0"], f0)
    with pytest.raises(ValueError, match="walkers must be"):
        quiet_sample(table, MODEL, fixed_fit, walkers=1, steps=5)
    with pytest.raises(ValueError, match="fewer than twice"):
        quiet_sample(table, MODEL, result, walkers=6, steps=5)
    with pytest.raises(ValueError, match="another table"):
        other, _ = synthetic(seed=1, samples=200)
        quiet_sample(other, MODEL, fixed_fit, walkers=4, steps=5)
    with pytest.raises(ValueError, match="sigma='table'"):
        bare = MeasurementTable.from_arrays(table.wi, table.wo, table.values)
        quiet_sample(bare, MODEL, fixed_fit, walkers=4, steps=5, sigma="table")
    with pytest.raises(ValueError, match="likelihood"):
        quiet_sample(table, MODEL, fixed_fit, walkers=4, steps=5, likelihood="cauchy")
    with pytest.raises(ValueError, match="fix="):
        quiet_sample(table, MODEL, fixed_fit, walkers=4, steps=5, fix={"alpha": 0.1})


# ---------------------------------------------------------------------- calibration
#: Tables of the calibration test (the 100-table coverage run is
#: ``benchmarks/bench_posterior.py calibration``).
CALIBRATION_TABLES = 6


def test_calibration_fast():
    """Posteriors of known truth on 6 tables, tested with bands that can fail either way.

    Per table, the squared Mahalanobis distance of the truth from the posterior mean under
    the posterior covariance is chi-square with 4 degrees of freedom for a calibrated,
    near-Gaussian posterior; the sum over the tables is chi-square with 24. Its two-sided
    0.1 % band catches intervals about 1.5x too narrow or 1.8x too wide. The 24 intervals
    at 90 % (4 per table, correlated within one) only bound the coverage from below: at
    this size 24 of 24 inside has probability 0.9^24 = 8 %, so no upper bound is testable;
    too wide is the chi-square band's job, and the posterior sd against the Laplace one.
    """
    from scipy import stats

    d2, hits, ratios = [], [], []
    for seed in range(100, 100 + CALIBRATION_TABLES):
        table, truth = synthetic(seed=seed)
        result = microfit.fit(table, MODEL, coarse=None)
        post = quiet_sample(table, MODEL, result, walkers=16, steps=800, seed=seed)
        t = np.r_[truth["alpha"], truth["f0"]]
        dev = post.chain.mean(axis=0) - t
        d2.append(float(dev @ np.linalg.solve(np.cov(post.chain.T), dev)))
        for name in ("alpha", "f0"):
            lo, hi = post.interval(name, 0.9)
            tn = np.atleast_1d(truth[name])
            hits += list((lo <= tn) & (tn <= hi))
            ratios += list(np.atleast_1d(post.summary[name]["std"])
                           / np.atleast_1d(result.stderr[name]))
    dof = 4 * CALIBRATION_TABLES
    total = sum(d2)
    assert stats.chi2.ppf(5e-4, dof) < total < stats.chi2.ppf(1 - 5e-4, dof), d2
    assert np.mean(hits) >= stats.binom.ppf(1e-3, len(hits), 0.9) / len(hits), hits
    assert 0.8 < np.median(ratios) < 1.25, ratios


# ---------------------------------------------------------------------- the package
def test_posterior_and_plot_modules_import_emcee_and_matplotlib_lazily():
    # The suite's one import probe (helpers.import_probe), after import microfit.fitting.
    # posterior and microfit.plot.
    assert loaded_packages("lazy", ("emcee", "matplotlib")) == []


def test_cli_posterior_writes_a_valid_json(copper, tmp_path, monkeypatch):
    jsonschema = pytest.importorskip("jsonschema")
    from microfit import cli
    from microfit.io.fit_json import SCHEMA_PATH

    table, _, _ = copper
    csv = tmp_path / "copper.csv"
    table.to_csv(csv)
    monkeypatch.setenv("MICROFIT_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "fit.json"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            code = cli.main(["fit", str(csv), "-o", str(out), "--posterior", "--walkers", "8",
                             "--steps", "100", "--chain", str(tmp_path / "c.npz"), "--quiet",
                             "--plot", str(tmp_path / "fig.png")])
    finally:  # the CLI turns the persistent executable cache on for the process
        microfit.fitting.disable_persistent_cache()
    doc = json.loads(out.read_text())
    # The documented exit status: 0 when the fit and the posterior converged, else 1 (100
    # steps are far from 50 autocorrelation times: 1 here).
    assert code == (0 if doc["fit"]["converged"] and doc["fit"]["posterior"]["converged"] else 1)
    assert not doc["fit"]["posterior"]["converged"] and code == 1
    jsonschema.validate(doc, json.loads(SCHEMA_PATH.read_text()))
    assert set(doc["parameters"]["alpha"]["posterior"]) == {
        "median", "mean", "std", "q05", "q16", "q84", "q95"}
    assert doc["fit"]["posterior"]["n_steps"] == 100
    assert (tmp_path / "c.npz").exists()
    assert (tmp_path / "fig.png").read_bytes()[:4] == b"\x89PNG"
