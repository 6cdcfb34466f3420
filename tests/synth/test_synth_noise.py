"""data_synth.noise: each model has its stated statistics; the chain is seeded and deterministic."""

import math

import numpy as np
import pytest

from data_synth import noise as N

N_SAMPLES = 100_000


def _pairs(n, seed=0):
    """Directions with a spread of elevations (both above the horizon)."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.05, 1.0, size=(n, 2))
    phi = rng.uniform(0, 2 * math.pi, size=(n, 2))
    r = np.sqrt(1 - z * z)
    wi = np.stack([r[:, 0] * np.cos(phi[:, 0]), r[:, 0] * np.sin(phi[:, 0]), z[:, 0]], -1)
    wo = np.stack([r[:, 1] * np.cos(phi[:, 1]), r[:, 1] * np.sin(phi[:, 1]), z[:, 1]], -1)
    return wi, wo


def _truth(n, seed=1):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.05, 5.0, size=(n, 3))


def _run(spec, f, wi, wo, seed=7):
    return N.apply_noise(N.parse_noise(spec), f, wi, wo, np.random.SeedSequence(seed))


def test_lognormal_sigma_is_recovered_within_5_percent():
    wi, wo = _pairs(N_SAMPLES)
    f = _truth(N_SAMPLES)
    res = _run("lognormal:sigma=0.08", f, wi, wo)
    log_res = np.log(res.values / f)
    assert abs(log_res.std() / 0.08 - 1) < 0.05
    # Median-unbiased: the mean log residual is 0 (within 4 standard errors).
    assert abs(log_res.mean()) < 4 * 0.08 / math.sqrt(log_res.size)
    np.testing.assert_allclose(res.sigma, 0.08 * res.values)


def test_gaussian_floor_has_its_sigma_and_zero_mean():
    wi, wo = _pairs(N_SAMPLES)
    f = _truth(N_SAMPLES)
    res = _run("gaussian:sigma=0.002", f, wi, wo)
    d = res.values - f
    assert abs(d.std() / 0.002 - 1) < 0.05
    assert abs(d.mean()) < 4 * 0.002 / math.sqrt(d.size)
    np.testing.assert_array_equal(res.sigma, 0.002)


def test_gaussian_keeps_or_clips_negative_readings():
    wi, wo = _pairs(1000)
    f = np.full((1000, 1), 1e-4)
    keep = _run("gaussian:sigma=0.01", f, wi, wo)
    clip = _run("gaussian:sigma=0.01,negative=clip", f, wi, wo)
    assert (keep.values < 0).any()
    assert (clip.values >= 0).all()


def test_poisson_counts_have_mean_equal_to_variance():
    n = N_SAMPLES
    wi, wo = _pairs(n)
    f = np.full((n, 3), 2.0)
    model = N.Poisson(exposure=40.0)
    res = N.apply_noise((model,), f, wi, wo, np.random.SeedSequence(3))
    scale = model.scale(wi)
    counts = res.values * scale
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)  # whole photon counts
    mu = f * scale
    z = (counts - mu) / np.sqrt(mu)  # standardised: mean 0, variance 1
    assert abs(z.mean()) < 4 / math.sqrt(z.size)
    assert abs(z.var() - 1) < 0.05
    np.testing.assert_allclose(res.sigma, np.sqrt(np.maximum(counts, 1)) / scale)
    # Grazing incidence gets fewer photons, so a larger relative error.
    rel = np.abs(res.values / f - 1)
    assert rel[wi[:, 2] < 0.2].mean() > 2 * rel[wi[:, 2] > 0.8].mean()


def test_poisson_without_the_cosine_has_constant_exposure():
    wi, wo = _pairs(10)
    model = N.Poisson(exposure=100.0, cosine=False)
    np.testing.assert_array_equal(model.scale(wi), 100.0)


def test_outlier_fraction_is_within_its_binomial_error():
    n, p = N_SAMPLES, 0.02
    wi, wo = _pairs(n)
    f = _truth(n)
    res = _run(f"outliers:fraction={p},min_factor=3,max_factor=30", f, wi, wo)
    k = int(res.outlier.sum())
    assert abs(k - n * p) < 4 * math.sqrt(n * p * (1 - p))
    np.testing.assert_array_equal(res.values[~res.outlier], f[~res.outlier])  # others untouched
    g = res.values[res.outlier] / f[res.outlier]
    np.testing.assert_allclose(g, g[:, :1] * np.ones((1, 3)))  # one factor per row
    mag = np.abs(np.log(g[:, 0]))
    assert mag.min() >= math.log(3) - 1e-12 and mag.max() <= math.log(30) + 1e-12
    assert abs((g[:, 0] > 1).mean() - 0.5) < 4 * math.sqrt(0.25 / k)  # both signs
    assert res.sigma is None  # no Gaussian sigma for gross errors


@pytest.mark.parametrize("mark", ["nan", "negative"])
def test_missing_fraction_and_marks(mark):
    n, p = N_SAMPLES, 0.05
    wi, wo = _pairs(n)
    f = _truth(n)
    res = _run(f"lognormal:sigma=0.01+missing:fraction={p},mark={mark}", f, wi, wo)
    k = int(res.invalid.sum())
    assert abs(k - n * p) < 4 * math.sqrt(n * p * (1 - p))
    bad = res.values[res.invalid]
    if mark == "nan":
        assert np.isnan(bad).all() and np.isnan(res.sigma[res.invalid]).all()
    else:
        assert (bad == -1.0).all() and (res.sigma[res.invalid] == -1.0).all()
    assert np.isfinite(res.values[~res.invalid]).all() and (res.values[~res.invalid] > 0).all()


def test_a_marked_row_stays_marked_through_later_stages():
    wi, wo = _pairs(2000)
    f = _truth(2000)
    res = _run("missing:fraction=0.1,mark=negative+lognormal:sigma=0.1+outliers:fraction=0.5",
               f, wi, wo)
    assert (res.values[res.invalid] == -1.0).all()
    assert not (res.outlier & res.invalid).any()


def test_grazing_noise_grows_towards_grazing_with_its_stated_sigma():
    n = N_SAMPLES
    wi, wo = _pairs(n)
    f = _truth(n)
    model = N.Grazing(sigma=0.02, power=1.0, max_sigma=0.5)
    res = N.apply_noise((model,), f, wi, wo, np.random.SeedSequence(5))
    s = model.log_sigma(wi, wo)
    z = np.log(res.values / f) / s
    assert abs(z.std() - 1) < 0.05
    c = np.minimum(wi[:, 2], wo[:, 2])
    np.testing.assert_allclose(s[:, 0], np.minimum(0.02 / c, 0.5))
    spread = np.abs(np.log(res.values / f)).mean(axis=1)
    assert spread[c < 0.1].mean() > 5 * spread[c > 0.9].mean()


def test_sigmas_of_a_chain_add_in_quadrature():
    wi, wo = _pairs(1000)
    f = _truth(1000)
    res = _run("gaussian:sigma=0.01+gaussian:sigma=0.02", f, wi, wo)
    np.testing.assert_allclose(res.sigma, math.hypot(0.01, 0.02))


def test_same_seed_same_values_and_later_stages_leave_earlier_ones_alone():
    wi, wo = _pairs(5000)
    f = _truth(5000)
    spec = "poisson:exposure=1e3+lognormal:sigma=0.05+outliers:fraction=0.1+missing:fraction=0.1"
    a, b = _run(spec, f, wi, wo, seed=9), _run(spec, f, wi, wo, seed=9)
    c = _run(spec, f, wi, wo, seed=10)
    np.testing.assert_array_equal(a.values, b.values)
    np.testing.assert_array_equal(a.sigma, b.sigma)
    assert not np.array_equal(a.values, c.values, equal_nan=True)
    first = _run("poisson:exposure=1e3+lognormal:sigma=0.05", f, wi, wo, seed=9)
    more = _run("poisson:exposure=1e3+lognormal:sigma=0.05+outliers:fraction=0", f, wi, wo, seed=9)
    np.testing.assert_array_equal(first.values, more.values)


def test_every_model_documents_its_maximum_likelihood_loss():
    for name, cls in N.NOISE_MODELS.items():
        assert cls.name == name and len(cls.ml_loss) > 10
        assert cls().describe()["ml_loss"] == cls.ml_loss


@pytest.mark.parametrize(
    "spec, match",
    [
        ("speckle:sigma=1", "unknown noise model 'speckle'"),
        ("lognormal:sigma=-1", "sigma must be > 0"),
        ("lognormal:width=1", "unknown option.*width.*lognormal"),
        ("outliers:fraction=1.5", "fraction must be in"),
        ("missing:mark=zero", "mark must be"),
        ("lognormal:sigma", "not key=value"),
    ],
)
def test_bad_noise_specs_name_the_problem(spec, match):
    with pytest.raises(ValueError, match=match):
        N.parse_noise(spec)


def test_empty_spec_is_no_noise():
    assert N.parse_noise(None) == () and N.parse_noise("none") == ()
