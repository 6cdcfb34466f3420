"""The least-squares losses (:mod:`microfit.fitting.losses`): each under its own noise model.

The losses docstring claims which noise model each loss is the maximum-likelihood match for,
and that the log loss is biased by about ``-sigma^2/2`` in ``log f`` under Gaussian
*multiplicative* noise ``y = f (1 + e)``, unbiased under log-normal noise ``y = f exp(e)``.
These tests draw data from each noise model and check the fit against the truth.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

import microfit
from fit_cases import canonical_truth, entry, fit_quiet, free_entries, near_normal_table, synth
from microfit.fitting import losses

# --------------------------------------------------------------------------- the bias claim

SIGMA = 0.1
F0 = np.array([0.9, 0.6, 0.3])
ALPHA = 0.2
N_BIAS = 10_000


def _near_normal_f(wi, wo):
    model = microfit.Model()
    return model.eval(model.params(alpha=ALPHA, f0=F0, dtype=jnp.float64), wi, wo)


def test_log_loss_bias_under_multiplicative_noise():
    """Log residuals: bias ~ -sigma^2/2 in log F0 under y = f(1+e), none under y = f exp(e).

    Directions within 20 degrees of the normal, so Schlick's ``(1 - cos)^5`` term is below
    2e-6 and F0 is a pure factor of f: the fitted log F0 is then the mean of the log noise.
    Per channel its standard deviation is sigma / sqrt(N) = 1e-3, over three channels
    5.8e-4; the tolerance is 4 of those (2.3e-3), while the claimed bias is 5e-3, so the two
    noise models are told apart. Both tables use the same normal draws e (common random
    numbers), so the difference of the two biases, mean(log(1 + s e) - s e), has a standard
    deviation of only ~s^2 / sqrt(2 * 3N) = 4e-5: it must be -s^2/2 to within 10 % (the next
    term of the series, -3 s^4/4, is 1.5 % of it).
    """
    fix = {"alpha": ALPHA}
    model = microfit.Model()
    biases = {}
    for kind, noise in (("gaussian", lambda f, e: f * (1.0 + SIGMA * e)),
                        ("lognormal", lambda f, e: f * np.exp(SIGMA * e))):
        table, _, e = near_normal_table(_near_normal_f, N_BIAS, 20.0, seed=1, noise=noise)
        result, caught = fit_quiet(table, model, fix=fix, coarse=None)
        assert result.converged, result.diagnostics["message"]
        assert not caught, caught
        biases[kind] = float(np.mean(np.log(result.params["f0"]) - np.log(F0)))
    se = SIGMA / math.sqrt(3 * N_BIAS)
    half = -0.5 * SIGMA**2
    print(f"log F0 bias: gaussian multiplicative {biases['gaussian']:.5f}, "
          f"log-normal {biases['lognormal']:.5f} (claim {half:.5f}, 0; SE {se:.1e})")
    assert abs(biases["lognormal"]) < 4 * se
    assert abs(biases["gaussian"] - half) < 4 * se
    diff = biases["gaussian"] - biases["lognormal"]
    assert diff == pytest.approx(half, rel=0.1)


# --------------------------------------------------------------------------- each loss

#: A monochrome GGX + Lambertian truth: f >= 0.1/pi everywhere, so additive noise of 1e-3
#: (divided by cos(theta_i) >= sin(20 deg) for the cosine loss) never makes a value negative.
LOSS_TRUTH = dict(diffuse=True, alpha=0.2, f0=0.5, diffuse_albedo=0.1)


def _truth_table():
    return synth(None, LOSS_TRUTH, seed=21, min_elevation=20.0)


def _noisy(noise, sigma=None):
    clean, truth = _truth_table()
    rng = np.random.default_rng(22)
    f = np.asarray(clean.values)
    y = noise(f, rng.standard_normal(f.shape), clean.cos_i[:, None])
    assert np.all(y > 0)
    sig = None if sigma is None else sigma(f)
    return microfit.MeasurementTable.from_arrays(clean.wi, clean.wo, y, sigma=sig), truth


#: loss -> (noise model whose maximum likelihood the loss is, the table's sigma or None).
NOISE_OF_LOSS = {
    # y = f exp(s e): log y - log f = s e.
    "log": (lambda f, e, c: f * np.exp(0.02 * e), None),
    # y = f / (1 + s e): (f - y) / y = s e exactly (relative error of the reading).
    "relative": (lambda f, e, c: f / (1.0 + 0.02 * e), None),
    # y cos = f cos + s e: additive noise on the measured radiance (Ngan et al. 2005).
    "cosine": (lambda f, e, c: f + 1e-3 * e / c, None),
    # y = f + sigma_i e with a known, per-sample sigma_i.
    "sigma": (lambda f, e, c: f + (0.02 * f + 1e-3) * e, lambda f: 0.02 * f + 1e-3),
}


@pytest.mark.parametrize("loss", list(NOISE_OF_LOSS))
def test_loss_recovers_truth_under_its_noise_model(loss):
    noise, sigma = NOISE_OF_LOSS[loss]
    table, truth = _noisy(noise, sigma)
    result, caught = fit_quiet(table, truth.model, loss=loss)
    assert result.converged, result.diagnostics["message"]
    assert not caught, caught
    assert result.diagnostics["loss"] == loss
    if loss == "sigma":
        assert result.diagnostics["covariance"].startswith("absolute")
    want = canonical_truth(truth)
    for label, value, err in free_entries(result):
        assert 0 < err < 0.05 * abs(entry(want, label)), (label, err)
        assert abs(value - entry(want, label)) < 4 * err, (label, value, entry(want, label), err)


def test_sigma_loss_needs_sigma():
    table, truth = _truth_table()
    with pytest.raises(ValueError, match="sigma"):
        microfit.fit(table, truth.model, loss="sigma")


def test_robust_loss_beats_log_loss_with_outliers():
    """5 % gross outliers (factors 3-30, either sign) on 1 % log-normal noise: the robust loss
    recovers the truth much better than the log loss, and within its own standard errors."""
    table, truth = synth(None, LOSS_TRUTH, seed=23, min_elevation=20.0,
                         noise="lognormal:sigma=0.01+outliers:fraction=0.05")
    want = canonical_truth(truth)

    def rel_errors(result):
        return {label: abs(value / entry(want, label) - 1.0)
                for label, value, _ in free_entries(result)}

    log_fit, _ = fit_quiet(table, truth.model, loss="log")
    robust, caught = fit_quiet(table, truth.model, loss="robust")
    assert robust.converged, robust.diagnostics["message"]
    assert robust.diagnostics["robust_scale"] > 0
    e_log, e_robust = rel_errors(log_fit), rel_errors(robust)
    print("relative errors: log", e_log, "robust", e_robust)
    assert max(e_robust.values()) < 0.25 * max(e_log.values())
    for label, value, err in free_entries(robust):
        assert abs(value - entry(want, label)) < 5 * err, (label, value, err)


@pytest.mark.parametrize("with_sigma", [True, False], ids=["sigma-columns", "no-sigma"])
def test_robust_loss_recovers_gold_with_outliers(with_sigma):
    """data-synth's gold with its ``outliers`` noise model (3 %, factors 3-30 either way): the
    robust loss puts the truth within 3 standard errors whether or not the table carries
    sigma columns (with them, a scale from a non-robust preliminary fit kept the outliers:
    alpha 0.196 at 2 %), and counts about as many outliers as were drawn."""
    from data_synth.generate import synthesize

    tb = synthesize("gold", geometry="goniometer", samples=600,
                    noise="lognormal:sigma=0.03+outliers:fraction=0.03", seed=5)
    table = microfit.MeasurementTable.from_arrays(tb.wi, tb.wo, tb.values,
                                                  sigma=tb.sigma if with_sigma else None)
    result, _ = fit_quiet(table, microfit.Model(), loss="robust")
    assert result.converged, result.diagnostics["message"]
    alpha, se = float(result.params["alpha"]), float(result.stderr["alpha"])
    assert abs(alpha - 0.09) < 3 * se, (alpha, se)
    f0_truth = np.array([1.0, 0.782478510371, 0.343417190692])
    f0_se = np.nan_to_num(np.asarray(result.stderr["f0"]), nan=0.0)  # F0 R = 1: on its bound
    assert np.all(np.abs(np.asarray(result.params["f0"]) - f0_truth) < 3 * f0_se + 1e-3)
    expected = 0.03 * table.n_samples
    assert 0.5 * expected <= result.diagnostics["robust_downweighted"] <= 2 * expected


# --------------------------------------------------------------------------- residuals


def test_residual_definitions():
    """The residual of each loss at a few hand-computed points."""
    f = jnp.array([1.0, 2.0, 0.5])
    y = jnp.array([2.0, 2.0, 1.0])
    cos_i = jnp.array([0.5, 1.0, 0.25])
    eps, scale = 0.0, 1.0
    r = lambda loss, **kw: np.asarray(  # noqa: E731
        losses.residual(loss, f, y, eps, cos_i, scale, **kw))
    np.testing.assert_allclose(r("log"), np.log([0.5, 1.0, 0.5]))
    np.testing.assert_allclose(r("relative"), [-0.5, 0.0, -0.5])
    np.testing.assert_allclose(r("cosine"), [-0.5, 0.0, -0.125])
    np.testing.assert_allclose(r("sigma"), [-1.0, 0.0, -0.5])
    # Cauchy: r^2 -> c^2 log(1 + (r/c)^2), sign kept; ~ r for |r| << c.
    c = 0.3
    rl = np.log([0.5, 1.0, 0.5])
    want = np.sign(rl) * c * np.sqrt(np.log1p((rl / c) ** 2))
    np.testing.assert_allclose(r("robust", cauchy_c=c), want, rtol=1e-12)
    tiny = np.asarray(losses.residual("robust", jnp.array([1.0 + 1e-6]), jnp.array([1.0]),
                                      0.0, 1.0, 1.0, 1.0))
    np.testing.assert_allclose(tiny, np.log(1.0 + 1e-6), rtol=1e-9)
    # The scale multiplies every loss's residual.
    np.testing.assert_allclose(
        np.asarray(losses.residual("sigma", f, y, eps, cos_i, 1.0 / jnp.array([0.5, 1, 2]))),
        [-2.0, 0.0, -0.25])
