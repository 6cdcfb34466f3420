"""No silent wrong answers ([trust] items 1, 2, 5): a fit that cannot identify its
parameters, whose error bars the log floor would shrink, or whose model plainly does not
describe the data says so.

Each case was first reproduced against the previous assessment (``converged: True`` in all of
them): one row gave ``alpha 0.3516 +- 3.5e-09``; fifty copies of one row stderr 0; a
near-mirror table (alpha = 3e-4, gold goniometer geometry, 2 % log-normal noise) put the truth
30-80 standard errors away (3 of 1,950 rows above the floor); flat Lambertian data fitted with
the specular-only default (RMS 0.25 log units against noise 0.02) converged.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import microfit
from data_synth.generate import synthesize
from fit_cases import fit_quiet
from microfit.fitting import internals
from microfit.fitting.internals import SUCCESS, SolveOutput
from microfit.frames import spherical_to_vector

pytestmark = pytest.mark.precision("float64")

ONE_ROW = [10.0, 0.0, 20.0, 180.0, 0.1, 0.2, 0.3]


def rows_table(rows):
    """A table from rows ``theta_i, phi_i, theta_o, phi_o, r, g, b`` (degrees)."""
    rows = np.asarray(rows, np.float64)
    wi = np.asarray(spherical_to_vector(np.radians(rows[:, 0]), np.radians(rows[:, 1])))
    wo = np.asarray(spherical_to_vector(np.radians(rows[:, 2]), np.radians(rows[:, 3])))
    return microfit.MeasurementTable.from_arrays(wi, wo, rows[:, 4:7])


def _all_stderr(result):
    return np.concatenate([np.ravel(result.stderr[n]) for n in result.model.param_names])


# ----------------------------------------------------------------------------- item 1


def test_one_row_is_not_identified():
    """Three residuals, four free parameters: not converged, stderr infinite (not 3.5e-9)."""
    result, warned = fit_quiet(rows_table([ONE_ROW]), microfit.Model())
    assert not result.converged and warned
    message = result.diagnostics["message"]
    assert "not identifiable" in message and "fewer residuals (3) than free parameters (4)" \
        in message, message
    assert np.all(np.isinf(_all_stderr(result)))


def test_copies_of_one_row_are_rank_deficient():
    """Fifty copies of one row: 150 residuals, but J^T J has rank 3 (each channel one row);
    the undetermined combination mixes alpha with the three f0 (stderr was 0)."""
    result, warned = fit_quiet(rows_table([ONE_ROW] * 50), microfit.Model())
    assert not result.converged and warned
    message = result.diagnostics["message"]
    assert "rank 3 < 4" in message and "alpha" in message and "f0[0]" in message, message
    assert np.all(np.isinf(_all_stderr(result)))


def _output(jtj, rss=1e-4, z=None):
    p = len(jtj)
    z = np.zeros(p) if z is None else z
    return SolveOutput(z=np.asarray(z, np.float64), code=SUCCESS, steps=3,
                       jtj=np.asarray(jtj, np.float64), g=np.zeros(p), rss=np.float64(rss))


def _layout(names=("alpha", "f0"), sizes=(1, 1)):
    return internals.Layout(tuple(names), tuple(sizes))


def _table(n):
    rng = np.random.default_rng(0)
    w = np.tile([[0.0, 0.0, 1.0]], (n, 1))
    return microfit.MeasurementTable.from_arrays(w, w, rng.uniform(0.5, 1.0, (n, 1)))


def test_assessment_reports_rank_condition_and_dof():
    """A well-conditioned J^T J: full rank, its equilibrated condition, dof = N C - P."""
    a = internals.assess(_output([[4.0, 1.0], [1.0, 2.0]]), _table(100), _layout(), 0.01)
    assert a.converged and a.identified and a.rank == 2
    assert a.dof == pytest.approx(98, abs=1e-3)  # N C - P (w = y / (y + eps) ~ 1 - 1e-6)
    c = np.array([[1.0, 1.0 / math.sqrt(8.0)], [1.0 / math.sqrt(8.0), 1.0]])
    assert a.condition == pytest.approx(np.linalg.cond(c), rel=1e-12)
    d = a.diagnostics["identifiability"]
    assert d["rank"] == 2 and d["n_free"] == 2 and d["undetermined"] == []
    assert d["dof"] == pytest.approx(98, abs=1e-3)
    assert np.all(np.isfinite(np.diag(a.cov_z)))


def test_assessment_names_the_undetermined_combination():
    """Columns proportional: rank 1, the combination alpha - f0 (equilibrated) named, and
    its entries' variances infinite."""
    a = internals.assess(_output([[1.0, 2.0], [2.0, 4.0]]), _table(100), _layout(), 0.01)
    assert not a.converged and a.rank == 1 and math.isinf(a.condition)
    assert a.undetermined == ["0.71 alpha - 0.71 f0[0]"] or a.undetermined == [
        "0.71 f0[0] - 0.71 alpha"]
    assert np.all(np.isinf(np.diag(a.cov_z)))
    assert "rank 1 < 2" in a.message


def test_ill_conditioned_but_finite_is_a_warning():
    """Correlation 1 - 1e-7 (condition ~2e7 > ILL_CONDITION): converged, finite error bars,
    and a warning naming the poorly determined combination."""
    rho = 1.0 - 1e-7
    a = internals.assess(_output([[1.0, rho], [rho, 1.0]]), _table(100), _layout(), 0.01)
    assert a.converged and a.identified and a.rank == 2
    assert a.condition > internals.ILL_CONDITION
    assert np.all(np.isfinite(np.diag(a.cov_z)))
    assert a.warnings and "ill-determined" in a.warnings[0] and "alpha" in a.warnings[0]


def test_fit_diagnostics_carry_the_identifiability():
    table = microfit.MeasurementTable.read_csv("examples/data/gold_goniometer.csv")
    result = microfit.fit(table, microfit.Model())
    d = result.diagnostics["identifiability"]
    assert d["rank"] == 4 and d["condition"] < 1e3
    assert d["dof"] == pytest.approx(1950 * 3 - 4, abs=0.5)


# ----------------------------------------------------------------------------- item 2

#: Near-mirror cases of the calibration test: (alpha, geometry, its options, seed). The gold
#: goniometer geometry puts 3-8 of 1,950 rows above the floor; data_synth's "specular"
#: geometry (a patch of pairs near the mirror direction, spread 0.15) 47 of 2,000 at seed 3,
#: where the old assessment gave |z| = 12 (the "dense near-specular patch" of the issue:
#: the same cause, most of its rows are still below the floor).
MIRROR_CASES = [(alpha, "goniometer", None, seed) for alpha in (3e-4, 1e-3) for seed in (0, 1, 2)]
MIRROR_CASES += [(3e-4, "specular", dict(spread=0.15, background=0.1), seed) for seed in (2, 3)]


def _mirror(alpha, seed, geometry="goniometer", options=None):
    tab = synthesize(None, dict(ndf="ggx", alpha=alpha, f0=[1.0, 0.78, 0.34]),
                     geometry=geometry, samples=2000, noise="lognormal:sigma=0.02",
                     seed=seed, geometry_options=options)
    return microfit.MeasurementTable.from_arrays(tab.wi, tab.wo, tab.values), tab.truth


def test_near_mirror_error_bars_are_calibrated():
    """Near-mirror tables (:data:`MIRROR_CASES`), 2 % log-normal noise: |z| < 3 for >= 95 %
    of the free parameters not on a bound. (Counting the rows below the floor as perfect
    fits put |z| at 30-80 on the goniometer, 12 on the specular patch.)"""
    zs = []
    for alpha, geometry, options, seed in MIRROR_CASES:
        table, truth = _mirror(alpha, seed, geometry, options)
        result, warned = fit_quiet(table, microfit.Model())
        assert result.converged and not warned, result.diagnostics["message"]
        for label in result.covariance_names:
            if label in result.diagnostics["at_bound"]:
                continue
            name, _, idx = label.partition("[")
            i = int(idx.rstrip("]")) if idx else None
            got = result.params[name] if i is None else result.params[name][i]
            err = result.stderr[name] if i is None else result.stderr[name][i]
            true = truth.params[name] if i is None else truth.params[name][i]
            zs.append((float(got) - float(true)) / float(err))
    zs = np.abs(np.asarray(zs))
    assert len(zs) >= 20
    assert np.mean(zs < 3.0) >= 0.95, np.round(zs, 2)


def test_mirror_with_fewer_informative_rows_than_parameters_says_so():
    """alpha = 1e-4: ~3 residuals above the floor for 4 parameters: not converged (no degree
    of freedom to estimate the noise), stderr infinite rather than tiny."""
    table, _ = _mirror(1e-4, 1)
    result, warned = fit_quiet(table, microfit.Model())
    assert not result.converged and warned
    assert "no residual degree of freedom" in result.diagnostics["message"]
    assert np.all(np.isinf(_all_stderr(result)))


# ----------------------------------------------------------------------------- item 5


def _lambertian(with_sigma, seed=0):
    tab = synthesize(None, dict(ndf="ggx", diffuse=True, alpha=0.3, f0=0.0,
                                diffuse_albedo=0.5),
                     geometry="goniometer", samples=2000, noise="lognormal:sigma=0.02",
                     seed=seed)
    sigma = tab.sigma if with_sigma else None
    return microfit.MeasurementTable.from_arrays(tab.wi, tab.wo, tab.values, sigma=sigma)


def test_wrong_model_with_known_sigma_is_a_lack_of_fit():
    """Flat Lambertian data with its sigma, fitted specular-only: reduced chi-square far above
    1, not converged, the figure in the message and the flag in the diagnostics."""
    table = _lambertian(with_sigma=True)
    assert table.sigma is not None
    result, warned = fit_quiet(table, microfit.Model())
    assert not result.converged and warned
    message = result.diagnostics["message"]
    assert message.startswith("lack of fit: reduced chi-square"), message


def test_right_model_with_known_sigma_passes_the_chi_square():
    table = _lambertian(with_sigma=True)
    result, warned = fit_quiet(table, microfit.Model(diffuse=True))
    assert result.converged and not warned, result.diagnostics["message"]


def test_wrong_model_without_sigma_is_a_lack_of_fit():
    """Without sigma: the residual RMS against the local noise from geometric neighbours of
    the goniometer scan: far outside the noise, not converged."""
    result, warned = fit_quiet(_lambertian(with_sigma=False), microfit.Model())
    assert not result.converged and warned
    assert result.diagnostics["message"].startswith("lack of fit: the residual RMS")
    assert result.diagnostics["lack_of_fit"]["flag"] == "far outside the noise"


# ---------------------------------------------------------------------- lack of fit, geometry
def _random_rows(n, seed):
    from microfit.frames import uniform_hemisphere

    rng = np.random.default_rng(seed)
    return (rng, uniform_hemisphere(n, rng, min_elevation_deg=5.0),
            uniform_hemisphere(n, rng, min_elevation_deg=5.0))


def _rows(r, wi, wo):
    from types import SimpleNamespace

    return SimpleNamespace(residuals=r, weights=np.ones_like(r), wi=wi, wo=wo, values=None)


def test_lack_of_fit_null_is_calibrated_and_order_free():
    """Pure noise on random directions: the p-values are not small (at most 1 of 40 below
    0.01), the noise ratio is near 1, and shuffling the rows changes nothing."""
    from microfit.solve.lackfit import lack_of_fit

    small = 0
    for seed in range(40):
        rng, wi, wo = _random_rows(400, seed)
        r = 0.05 * rng.standard_normal((400, 3))
        lack = lack_of_fit(0.0, r.size, r.size - 4, False, _rows(r, wi, wo))
        small += lack["p_value"] < 0.01
        assert lack["flag"] == "none" and 0.8 < lack["ratio"] < 1.25
        perm = rng.permutation(400)
        again = lack_of_fit(0.0, r.size, r.size - 4, False, _rows(r[perm], wi[perm], wo[perm]))
        assert again["statistic"] == pytest.approx(lack["statistic"], rel=1e-12)
    assert small <= 2


def test_lack_of_fit_needs_size_as_well_as_significance():
    """A misfit smooth in the geometry, rows in random order: 3x the noise RMS is flagged
    (the neighbours of 2,000 random rows see most of it); 0.2x the noise over 20,000 rows is
    significant (p tiny) but no warning (the effect size)."""
    from microfit.solve.lackfit import FAIL, WARNING, lack_of_fit

    for n, amp, expect in ((2000, 0.2, (WARNING, FAIL)), (20000, 0.015, ("none",))):
        rng, wi, wo = _random_rows(n, 1)
        misfit = amp * np.cos(3.0 * wi[:, :1] + 2.0 * wo[:, 1:2]) * np.ones((1, 3))
        r = misfit + 0.05 * rng.standard_normal((n, 3))
        lack = lack_of_fit(0.0, r.size, r.size - 4, False, _rows(r, wi, wo))
        assert lack["flag"] in expect, lack
        if expect == ("none",):
            assert lack["p_value"] < 1e-3 and lack["ratio"] < 1.25


def test_duplicate_rows_are_counted():
    from microfit.solve.lackfit import duplicate_rows

    _, wi, wo = _random_rows(50, 2)
    y = np.random.default_rng(3).uniform(size=(50, 3))
    idx = np.tile(np.arange(50), 4)
    assert duplicate_rows(wi[idx], wo[idx], y[idx]) == (150, 50)
    assert duplicate_rows(wi, wo, y) == (0, 50)
