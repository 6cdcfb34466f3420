"""microfit.fitting.report: the fit report states what the fit says, with the right numbers.

Properties, not copies: the chi-square is the sum of the squared sigma-scaled residuals
recomputed from the fitted BRDF; a correctly specified fit has a reduced chi-square within
its sampling spread of 1; AIC/BIC follow from n, k and the likelihood; rows, units and marks
follow the model (isotropic alpha once, rotation in degrees in the text and radians in the
dict, fixed values on one line, R/G/B).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import microfit
from data_synth.generate import synthesize
from microfit import MeasurementTable, Model
from microfit.fitting.report import fit_statistics, report, report_dict


@pytest.fixture(scope="module")
def gold():
    """An isotropic GGX table with sigmas (log-normal noise 3 %)."""
    tb = synthesize("gold", geometry="goniometer", samples=400, noise="lognormal:sigma=0.03",
                    seed=3)
    table = MeasurementTable.from_arrays(tb.wi, tb.wo, tb.values, sigma=tb.sigma)
    return table, microfit.fit(table, Model())


@pytest.fixture(scope="module")
def brushed():
    """An anisotropic table without sigmas, F0 held fixed."""
    tb = synthesize("brushed-aluminium", geometry="goniometer", samples=400,
                    noise="lognormal:sigma=0.02", seed=4)
    table = MeasurementTable.from_arrays(tb.wi, tb.wo, tb.values)
    return table, microfit.fit(table, Model(anisotropic=True), fix={"f0": 0.9})


def _rows(text, section):
    lines = text.splitlines()
    start = lines.index(section) + 1
    end = next((i for i in range(start, len(lines)) if lines[i].startswith("[[")), len(lines))
    return lines[start:end]


def test_chi_square_is_the_sum_of_squared_scaled_residuals(gold):
    table, result = gold
    stats = fit_statistics(result)
    f = np.asarray(result.eval(table.wi, table.wo))
    eps = 1e-6 * table.values.max(axis=0)  # the fit's default log floor
    r = (np.log(f + eps) - np.log(table.values + eps)) * (table.values + eps) / table.sigma
    assert stats.absolute and stats.n == table.n_samples * 3 and stats.n_free == 4
    assert 0.9 * stats.n < stats.dof <= stats.n - 4  # n - k, or the assessment's (floor)
    assert stats.chi2 == pytest.approx(np.sum(r ** 2), rel=1e-6)
    # Correctly specified noise: reduced chi-square within 4 of its sd sqrt(2 / dof) of 1.
    assert abs(stats.reduced_chi2 - 1.0) < 4 * math.sqrt(2.0 / stats.dof)
    assert stats.aic == pytest.approx(stats.chi2 + 2 * 4)
    assert stats.bic == pytest.approx(stats.chi2 + 4 * math.log(stats.n))
    assert np.isfinite(stats.log_evidence) and stats.log_evidence < -0.5 * stats.chi2


def test_isotropic_report_shows_alpha_once_with_rgb_and_correlations(gold):
    _, result = gold
    text = report(result)
    assert result.summary() == text == result.report()
    assert not text.startswith("Model(") and "Model(" not in text
    assert "GGX (Trowbridge-Reitz) microfacet, isotropic" in text
    params = _rows(text, "[[Parameters]]")
    names = [line.split("=")[0].strip() for line in params
             if "=" in line and not line.strip().startswith(("units", "fixed"))]
    assert names == ["alpha", "roughness", "f0 R", "f0 G", "f0 B"]
    assert "alpha_x" not in text and "alpha_y" not in text
    # lmfit's form: name = value +/- stderr (relative %), then the solver's start and bounds.
    alpha = next(line for line in params if line.split()[0] == "alpha").split()
    assert alpha[1] == "=" and alpha[3] == "+/-"
    assert float(alpha[2]) == pytest.approx(result.params["alpha"], rel=1e-5)
    assert float(alpha[4]) == pytest.approx(result.stderr["alpha"], rel=1e-3)
    assert alpha[5] == f"({100 * result.stderr['alpha'] / result.params['alpha']:.2g}%)"
    start = result.diagnostics["init"]["alpha"]
    assert alpha[6] == "init" and float(alpha[7]) == pytest.approx(start, rel=1e-3)
    assert alpha[8:] == ["bounds", "[0.0001,", "1]"]
    assert "chi-square" in text and "reduced chi-square" in text and "BIC" in text
    # AIC/BIC defined where printed; the assessment in words.
    assert "AIC                = " in text and "-2 log L + 2 k" in text and "k ln n" in text
    assert "    assessment         = fit converged" in text
    assert "lack of fit        = none: the residual RMS is" in text
    # Every correlation above 0.5 is listed, none below.
    corr = np.abs(result.correlation[np.triu_indices(4, 1)])
    assert len(_rows(text, "[[Correlations]] (|r| > 0.5)")) == max(int(np.sum(corr > 0.5)), 1)


def test_anisotropic_report_degrees_fixed_line_and_dict_radians(brushed):
    _, result = brushed
    text = report(result)
    rows = {line.split()[0]: line.split() for line in _rows(text, "[[Parameters]]")[1:]}
    assert rows["rotation"][5] == "deg"
    rotation = math.degrees(result.params["rotation"])
    assert float(rows["rotation"][2]) == pytest.approx(rotation, rel=1e-5)
    assert "fixed: f0 = 0.9 (all channels)" in text
    assert "0.9, 0.9, 0.9" not in text and "f0 R" not in text  # fixed: not a row per channel
    # Without sigmas: chi-square is the loss's sum of squares, said so; the residual RMS too.
    assert "residual RMS" in text and "log(f_fit / y)" in text
    assert "chi-square         = " in text and "no sigmas in the table" in text
    doc = report_dict(result)
    rot = next(p for p in doc["parameters"] if p["name"] == "rotation")
    assert rot["unit"] == "rad" and rot["value"] == pytest.approx(result.params["rotation"])
    assert doc["statistics"]["chi2"] is None and doc["statistics"]["n_free"] == 3
    n, k = doc["statistics"]["n"], 3
    neg2 = n * math.log(doc["statistics"]["rss"] / n)
    assert doc["statistics"]["bic"] == pytest.approx(neg2 + k * math.log(n))
    assert doc["model"]["words"].startswith("GGX")


def test_posterior_and_assessment_sections(gold):
    """A result carrying a posterior summary and assessment fields (made by hand: the
    report's arithmetic, not the sampler, is under test)."""
    _, result = gold
    post = {name: {"median": np.asarray(result.params[name]) * 1.01,
                   "q05": np.asarray(result.params[name]) * 0.99,
                   "q95": np.asarray(result.params[name]) * 1.03}
            for name in ("alpha", "f0")}
    diagnostics = dict(result.diagnostics, posterior={
        "converged": True, "walkers": 32, "n_steps": 1200, "burn_in": 200,
        "tau": {"alpha": 20.0, "f0[0]": 25.0}, "tau_max": 25.0, "acceptance_fraction": 0.4,
        "warnings": []}, identifiability={"rank": 4, "condition": 12.5})
    other = microfit.FitResult(result.model, result.params, result.stderr, result.covariance,
                               result.covariance_names, result.fixed, diagnostics, result.data,
                               posterior=post)
    text = report(other)
    section = _rows(text, "[[Posterior]]")
    assert any("independent samples ~ 1280" in line for line in section)  # 32 * 1000 / 25
    assert any("f0 R 25" in line for line in section)
    assert "posterior: median [5 %, 95 %]" in text
    alpha = next(line for line in text.splitlines() if line.strip().startswith("alpha "))
    median = alpha.split("posterior ")[1].split()[0]
    assert float(median) == pytest.approx(result.params["alpha"] * 1.01, rel=1e-5)
    assert "identifiability    = rank 4; condition 12.5 (largest / smallest" in text


def test_verdict_splits_solver_failure_from_lack_of_fit(gold):
    """"Not converged" in words: a solver that stopped vs a model that does not fit (with a
    hint and the stated choice for the standard errors), from the assessment's messages."""
    from microfit.fitting.report import verdict

    _, result = gold

    def variant(**diag):
        return microfit.FitResult(result.model, result.params, result.stderr,
                                  result.covariance, result.covariance_names, result.fixed,
                                  dict(result.diagnostics, **diag), result.data)

    stopped = variant(converged=False, message="maximum number of steps reached")
    assert verdict(stopped).kind == "solver"
    assert "solver did not converge: maximum number of steps" in report(stopped)
    lack = {"test": "chi-square (sigma given)", "ratio": 4.9, "p_value": 0.0, "dof": 1000.0,
            "reduced_chi2": 24.0, "flag": "far outside the noise"}
    misfit = variant(converged=False, lack_of_fit=lack,
                     message="lack of fit: reduced chi-square 24 on 1000 degrees of freedom")
    v = verdict(misfit)
    assert v.kind == "lack of fit"
    assert v.text.startswith("model does not fit the data (lack of fit): reduced chi-square 24")
    for hint in ("--diffuse", "--anisotropic", "--ndf beckmann", "microfit compare"):
        assert hint in v.text
    text = report(misfit)
    assert "standard errors below are conditional on this model" in text
    assert "they would be 4.9x larger" in text
    assert "lack of fit        = yes, far outside the noise: the residual RMS is 4.90x" in text
    assert report_dict(misfit)["assessment"]["verdict"]["kind"] == "lack of fit"


def test_comparison_table_explains_k_one_number_format_parameters_and_bounds(gold):
    """``compare``'s table: k explained, every delta in one fixed-point format (no mix of
    7209457.47 and 2.779e+07), the fitted parameters shown, a variant on a bound marked."""
    from microfit.comparison import Comparison, RankedFit

    _, result = gold
    stats = fit_statistics(result)
    bounded = microfit.FitResult(result.model, result.params, result.stderr, result.covariance,
                                 result.covariance_names, result.fixed,
                                 dict(result.diagnostics, at_bound=["alpha"]), result.data)
    ranking = [RankedFit("ggx", result.model, result, stats),
               RankedFit("beckmann", result.model, bounded, stats, delta_bic=7209457.47,
                         delta_aic=2.779e7)]
    text = Comparison(ranking).table()
    lines = text.splitlines()
    assert lines[0].split()[:5] == ["rank", "variant", "k", "BIC", "dBIC"]
    assert "7,209,457.5" in lines[2] and "27,790,000.0" in lines[2] and "e+" not in text
    assert "beckmann *" in lines[2] and "  * beckmann: alpha at a bound" in text
    assert f"alpha {result.params['alpha']:.3g}" in lines[1] and "f0 (" in lines[1]
    assert any(line.startswith("k: free parameters") for line in lines)
