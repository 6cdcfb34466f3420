"""Samplers of microfit.sampling and Model.sample/pdf: chi-square, normalisation, robustness."""

from __future__ import annotations

import itertools
import math
from functools import lru_cache, partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.special import erfc

import microfit
from microfit import ndf as _ndf
from microfit import sampling
from microfit.frames import spherical_to_vector

import chi2

pytestmark = pytest.mark.precision("float64")

# ----------------------------------------------------------------------------- cases

#: Every sampler: (ndf, sampling).
SAMPLERS = [
    ("ggx", "ndf"),
    ("ggx", "vndf"),
    ("ggx", "vndf-caps"),
    ("beckmann", "ndf"),
    ("beckmann", "vndf"),
]
ALPHAS = (0.05, 0.3, 1.0)
#: Elevations of wo in degrees (azimuth 30 degrees, off the anisotropy axes).
THETAS_O = (20.0, 60.0, 85.0)
#: Anisotropic cases use (alpha_x, alpha_y) = (alpha, ANISO_RATIO * alpha).
ANISO_RATIO = 0.4

#: The full matrix (90 cases): run by
#: ``PYTHONPATH=tests:tests/core python -m benchmarks.bench_chi2``.
ALL_CASES = list(itertools.product(SAMPLERS, (False, True), ALPHAS, THETAS_O))
#: The suite's covering subset: every sampler isotropic and anisotropic, every alpha and every
#: theta_o met by every NDF (10 cases; the other 80 are the benchmark's).
CASES = [
    (SAMPLERS[0], False, 0.05, 20.0), (SAMPLERS[0], True, 1.0, 85.0),
    (SAMPLERS[1], False, 0.3, 85.0), (SAMPLERS[1], True, 0.05, 60.0),
    (SAMPLERS[2], False, 1.0, 60.0), (SAMPLERS[2], True, 0.3, 20.0),
    (SAMPLERS[3], False, 0.3, 60.0), (SAMPLERS[3], True, 0.05, 85.0),
    (SAMPLERS[4], False, 1.0, 20.0), (SAMPLERS[4], True, 0.3, 85.0),
]
#: Sidak-corrected level of each chi-square test, family-wise p = 0.01 over the suite's cases
#: (the benchmark uses its own family size).
LEVEL = chi2.sidak(0.01, len(CASES))
N_SAMPLES = 100_000
#: Bound of the adaptive cell quadrature on a total probability: every one of the
#: ``n_theta x n_phi`` cells is refined until two levels agree within ``tol``.
N_CELLS = 40 * 80
#: ``tol`` of :func:`chi2.run`'s quadrature (0.01 expected samples per cell).
RUN_TOL = 0.01 / N_SAMPLES
#: ``tol`` of :func:`chi2.cell_probabilities` by default.
CELL_TOL = 1e-9


def uniforms(seed, n):
    """``n`` uniform pairs in [0, 1) from numpy (a jax.random draw compiles once per shape):
    for the tests whose property holds for any ``u``; the chi-square tests keep their keys."""
    return jnp.asarray(np.random.default_rng(seed).uniform(size=(n, 2)))


def case_id(case):
    (ndf, smp), aniso, alpha, theta = case
    return f"{ndf}-{smp}-{'aniso' if aniso else 'iso'}-a{alpha}-th{theta:g}"


@jax.jit  # one program (eagerly: one per operation)
def view_direction(theta_deg, phi_deg=30.0):
    """The unit direction at polar angle ``theta_deg``, azimuth ``phi_deg`` (degrees)."""
    return spherical_to_vector(jnp.deg2rad(theta_deg), jnp.deg2rad(phi_deg))


def _alphas(alpha, aniso):
    return (alpha, ANISO_RATIO * alpha) if aniso else (alpha, None)


#: The ``(ndf, sampling, anisotropic)`` variants of the cases: branches of ONE program for
#: sampling and one for the pdf, the variant passed as data (``lax.switch`` on an unbatched
#: index runs one branch), so the cases compile two programs, not two per variant.
VARIANTS = [(ndf, smp, aniso) for ndf, smp in SAMPLERS for aniso in (False, True)]


def _sample_one(u, wo, ax, ay, *, ndf, smp, aniso):
    return sampling.sample_full(wo, u, ax, ay if aniso else None, ndf=ndf, sampling=smp)[0]


def _pdf_one(w, wo, ax, ay, *, ndf, smp, aniso):
    return sampling.pdf_full(w, wo, ax, ay if aniso else None, ndf=ndf, sampling=smp)


@jax.jit
def _sample_full(variant, u, wo, ax, ay):
    branches = [partial(_sample_one, ndf=n, smp=s, aniso=a) for n, s, a in VARIANTS]
    return jax.lax.switch(variant, branches, u, wo, ax, ay)


@jax.jit
def _pdf_full(variant, w, wo, ax, ay):
    branches = [partial(_pdf_one, ndf=n, smp=s, aniso=a) for n, s, a in VARIANTS]
    return jax.lax.switch(variant, branches, w, wo, ax, ay)


def run_chi2(case, pdf=None, key=0, sampler=None, level=LEVEL):
    """The chi-square test of one case (shared with ``benchmarks/bench_chi2.py``)."""
    (ndf, smp), aniso, alpha, theta = case
    ax, ay = _alphas(alpha, aniso)
    ay = ax if ay is None else ay
    wo = view_direction(theta)
    variant = VARIANTS.index((ndf, smp, aniso))
    if sampler is None:
        def sampler(u):
            return _sample_full(variant, u, wo, ax, ay)
    if pdf is None:
        def pdf(w):
            return _pdf_full(variant, w, wo, ax, ay)
    k = jax.random.fold_in(jax.random.key(20240),
                           ALL_CASES.index(case) if case in ALL_CASES else key)
    return chi2.run(sampler, pdf, N_SAMPLES, k, level)


# ----------------------------------------------------------------------------- chi-square


@pytest.mark.parametrize("case", CASES, ids=case_id)
def test_chi2_every_sampler(case):
    """Histogram of reflected directions over the whole sphere against the integrated pdf."""
    result = run_chi2(case)
    assert result.passed, result.report(case_id(case))
    # The pdf is a density over the whole sphere (below-horizon directions included), to the
    # quadrature's own bound.
    assert abs(result.total_probability - 1.0) < N_CELLS * RUN_TOL, result.report(case_id(case))


def pdf_missing_cos(wo, alpha):
    """NDF-sampling pdf without cos(theta_m): the classic mistake."""

    @jax.jit  # one program per chunk shape, not one per operation
    def pdf(w):
        h = microfit.frames.half_vector(w, wo)
        m = h * jnp.where(h[..., 2] < 0, -1.0, 1.0)[..., None]
        return _ndf.D_ggx(m, alpha) / (4.0 * jnp.abs(jnp.sum(wo * m, axis=-1)))

    return pdf


def test_chi2_rejects_pdf_missing_cos_theta_m():
    """The harness has power: the classic wrong pdf is rejected (the other power checks, a
    pdf of another sampler and alpha 5 % off, are in ``benchmarks/bench_chi2.py``)."""
    case = (("ggx", "ndf"), False, 0.3, 60.0)
    result = run_chi2(case, pdf=pdf_missing_cos(view_direction(60.0), 0.3))
    assert not result.passed, result.report("wrong pdf accepted")


def test_chi2_through_model_api_with_rotation():
    """Model.sample with an anisotropy rotation, histogram against Model.pdf (upper part)."""
    model = microfit.Model(ndf="ggx", anisotropic=True)
    params = model.params(alpha_x=0.5, alpha_y=0.1, rotation=0.7, f0=1.0)
    wo = view_direction(70.0, 200.0)

    u = jax.random.uniform(jax.random.key(7), (N_SAMPLES, 2))
    wi, pdf = model.sample(params, jnp.broadcast_to(wo, (N_SAMPLES, 3)), u)
    # Below-horizon samples (pdf = 0) are all put on the south pole: one extra bin.
    pole = np.asarray([0.0, 0.0, -1.0])
    observed = chi2.histogram(np.where((np.asarray(pdf) > 0)[:, None], wi, pole))
    probs = chi2.cell_probabilities(
        lambda w: model.pdf(params, w, jnp.broadcast_to(wo, w.shape))
    )
    assert probs.sum() < 1.0
    probs += chi2.histogram(pole[None]) * (1.0 - probs.sum())
    result = chi2.chi2_test(observed, probs, N_SAMPLES, LEVEL)
    assert result.passed, result.report("Model.sample with rotation")


# ----------------------------------------------------------------------------- normalisation


@pytest.mark.parametrize("ndf", ["ggx", "beckmann"])
@pytest.mark.parametrize("aniso", [False, True], ids=["iso", "aniso"])
def test_microfacet_densities_integrate_to_one(ndf, aniso):
    """D(m) cos(theta_m) and D_wo(m) (Heitz 2014 eq. 2) integrate to 1 over the normals."""
    pdf_ndf = jax.jit(lambda m, ax, ay: sampling.pdf_ndf(m, ax, ay if aniso else None, ndf=ndf))
    d_vis = jax.jit(
        lambda m, wo, ax, ay: sampling.D_visible(m, wo, ax, ay if aniso else None, ndf=ndf)
    )
    for alpha, theta in itertools.product(ALPHAS, (0.0, 60.0, 85.0)):
        ax, ay = _alphas(alpha, aniso)
        ay = ax if ay is None else ay
        wo = view_direction(theta)
        total_ndf = chi2.cell_probabilities(lambda m: pdf_ndf(m, ax, ay)).sum()
        total_vis = chi2.cell_probabilities(lambda m: d_vis(m, wo, ax, ay)).sum()
        # To the quadrature's own bound, N_CELLS * CELL_TOL = 3.2e-6 (measured worst: 3e-12
        # for D cos, 1.1e-6 for Beckmann's visible normals).
        assert abs(total_ndf - 1.0) < N_CELLS * CELL_TOL, (alpha, theta, total_ndf)
        assert abs(total_vis - 1.0) < N_CELLS * CELL_TOL, (alpha, theta, total_vis)


@pytest.mark.parametrize("smp", ["vndf", "ndf"])
def test_upper_hemisphere_pdf_integrates_to_visible_fraction(smp):
    """Model.pdf integrates over the upper hemisphere to P(sample above the horizon) < 1."""
    model = microfit.Model(ndf="ggx")
    params = model.params(alpha=1.0, f0=1.0)
    wo = view_direction(85.0)
    upper = chi2.cell_probabilities(
        lambda w: model.pdf(params, w, jnp.broadcast_to(wo, w.shape), sampling=smp)
    ).sum()
    n = 400_000
    _, pdf = model.sample(params, jnp.broadcast_to(wo, (n, 3)), jax.random.key(3), sampling=smp)
    fraction = float(np.mean(np.asarray(pdf) > 0))
    sigma = math.sqrt(fraction * (1 - fraction) / n)
    assert upper < 0.97  # rough and grazing: a good share of the samples leaves downwards
    assert abs(upper - fraction) < 5 * sigma + 5e-4, (upper, fraction)


# ----------------------------------------------------------------------------- robustness


STRESS_ALPHAS = (1e-4, 1e-3, 0.05, 0.5, 1.0)
STRESS_THETAS = (0.0, 45.0, 80.0, 89.0, 89.99, 90.0 - 1e-5)


@partial(jax.jit, static_argnames=("ndf", "smp", "aniso"))
def _stress(wo, u, ax, ay, *, ndf, smp, aniso):
    wi, pdf = sampling.sample(wo[:, None], u[None], ax[:, None], ay[:, None] if aniso else None,
                              ndf=ndf, sampling=smp)
    norm_err = jnp.abs(jnp.linalg.norm(wi, axis=-1) - 1.0)
    below_ok = jnp.where(wi[..., 2] <= 0, pdf == 0, True)
    return (jnp.all(jnp.isfinite(wi), axis=(1, 2)), jnp.all(jnp.isfinite(pdf) & (pdf >= 0), axis=1),
            jnp.max(norm_err, axis=1), jnp.all(below_ok, axis=1))


STRESS_CASES = [(n, s, "float64") for n, s in SAMPLERS] + [
    ("ggx", "vndf", "float32"),  # the default samplers; NDF sampling ignores wo
    ("beckmann", "vndf", "float32"),
]


def _stress_inputs(dtype):
    grid = np.linspace(0.0, 1.0, 33)[:-1]
    edges = np.asarray([0.0, 1e-7, 0.5, 1.0 - 1e-7])
    u1, u2 = np.meshgrid(np.concatenate([grid, edges]), np.concatenate([grid, edges]))
    u = np.stack([u1, u2], axis=-1).reshape(-1, 2)
    u = jnp.asarray(np.minimum(u, 1.0 - np.finfo(dtype).eps), dtype)  # u in [0, 1)
    combos = list(itertools.product(STRESS_ALPHAS, STRESS_THETAS))
    wo = jnp.asarray(np.stack([view_direction(theta, 37.0) for _, theta in combos]), dtype)
    ax = jnp.asarray([alpha for alpha, _ in combos], dtype)
    return combos, wo, u, ax


@lru_cache(maxsize=None)
def _stress_results(dtype_name):
    """``{(ndf, smp, aniso): flags}`` of every stress case of a dtype, from ONE compiled
    program (ten programs of one sampler each compiled 2.3x slower in all, measured)."""
    dtype = jnp.dtype(dtype_name)
    keys = [(n, s, aniso) for n, s, d in STRESS_CASES if d == dtype_name for aniso in (False, True)]
    _, wo, u, ax = _stress_inputs(dtype)

    @jax.jit
    def every_case(wo, u, ax, ay):
        return [_stress(wo, u, ax, ay, ndf=n, smp=s, aniso=a) for n, s, a in keys]

    return dict(zip(keys, jax.device_get(every_case(wo, u, ax, ANISO_RATIO * ax))))


@pytest.mark.parametrize("ndf, smp, dtype", STRESS_CASES, ids=["-".join(c) for c in STRESS_CASES])
def test_samplers_finite_at_grazing_and_extreme_roughness(ndf, smp, dtype):
    combos = _stress_inputs(jnp.dtype(dtype))[0]
    for aniso in (False, True):
        finite_wi, finite_pdf, norm_err, below_ok = _stress_results(dtype)[(ndf, smp, aniso)]
        for k, combo in enumerate(combos):
            where = (combo, "aniso" if aniso else "iso")
            assert bool(finite_wi[k]) and bool(finite_pdf[k]), where
            assert float(norm_err[k]) < 100 * jnp.finfo(dtype).eps, where
            assert bool(below_ok[k]), where


@lru_cache(maxsize=None)
def _below_horizon_results():
    """``{(ndf, smp): (wi, pdf, pdf again)}`` for wo at and below the horizon, every sampler in
    one compiled program."""
    u = uniforms(1, 64)
    wo = jnp.asarray(np.stack([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], view_direction(120.0)]))

    @jax.jit
    def run(wo, u):
        out = []
        for ndf, smp in SAMPLERS:
            wi, pdf = sampling.sample(wo[:, None], u[None], 0.3, ndf=ndf, sampling=smp)
            out.append((wi, pdf, sampling.pdf(wi, wo[:, None], 0.3, ndf=ndf, sampling=smp)))
        return out

    return dict(zip(SAMPLERS, jax.device_get(run(wo, u))))


@pytest.mark.parametrize("ndf, smp", SAMPLERS, ids=[f"{n}-{s}" for n, s in SAMPLERS])
def test_wo_below_horizon_gives_weight_zero(ndf, smp):
    wi, pdf, pdf_again = _below_horizon_results()[(ndf, smp)]
    assert bool(np.all(np.isfinite(wi))) and bool(np.all(pdf == 0))
    assert bool(np.all(pdf_again == 0))


def test_pdf_gradients_are_finite():
    """Model.pdf is differentiable in the roughness, also for grazing and invalid pairs."""
    model = microfit.Model(ndf="beckmann", anisotropic=True)
    wo = jnp.asarray(np.stack([view_direction(t) for t in (0.0, 60.0, 89.99, 95.0)]))
    wi = jnp.asarray(np.stack([view_direction(t, 210.0) for t in (10.0, 60.0, 89.999, 100.0)]))

    def loss(ax, ay, rot):
        params = {"alpha_x": ax, "alpha_y": ay, "rotation": rot, "f0": jnp.ones(1)}
        return jnp.sum(model.pdf(params, wi, wo))

    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))
    for ax, ay in [(1e-4, 1e-4), (0.05, 0.01), (1.0, 0.3)]:
        grads = grad(ax, ay, 0.3)
        assert all(bool(np.isfinite(g)) for g in grads), (ax, ay, grads)


def test_beckmann_vndf_sample_derivatives():
    """d wi / d alpha of the Newton-inverted sampler: finite in both modes (u = 0, wo = n,
    grazing wo), and equal to finite differences (the implicit derivative). Anisotropic
    (the isotropic form shares the Newton iteration)."""

    def f(alpha, wo, u):
        return sampling.sample(wo, u, alpha, 0.5 * alpha, ndf="beckmann")

    def loss(alpha, wo, u):
        wi, pdf = f(alpha, wo, u)  # one trace of the sampler
        return jnp.sum(wi) + pdf

    def value_and_derivative(alpha, wo, u):
        # jax.jacfwd of a scalar input is this one jvp with tangent 1; its primal output
        # serves the finite differences below.
        return jax.jvp(lambda a: f(a, wo, u), (alpha,), (jnp.ones_like(alpha),))

    @jax.jit  # both modes in one program (two compile slower in all: per-program cost)
    def both_modes(alpha, wo, u):
        return (jax.vmap(jax.grad(loss), in_axes=(None, None, 0))(alpha, wo, u),
                jax.vmap(value_and_derivative, in_axes=(None, None, 0))(alpha, wo, u))

    one = float(np.nextafter(1.0, 0.0))
    vals = np.asarray([0.0, 1e-7, 0.25, 0.5, 0.95, 0.999, one])
    u = jnp.asarray(np.stack(np.meshgrid(vals, vals, indexing="ij"), axis=-1).reshape(-1, 2))
    for theta, alpha in itertools.product((0.0, 30.0, 80.0, 89.999, 90.0 - 1e-6), (1e-4, 0.3, 1.0)):
        wo = view_direction(theta)
        g_rev, (_, (d_wi, d_pdf)) = jax.device_get(both_modes(alpha, wo, u))
        assert np.all(np.isfinite(g_rev)), (theta, alpha)
        assert np.all(np.isfinite(d_wi)) and np.all(np.isfinite(d_pdf)), (theta, alpha)
    grid = np.linspace(0.05, 0.95, vals.size)  # same shape as u: no recompilation
    inner = jnp.asarray(np.stack(np.meshgrid(grid, grid, indexing="ij"), axis=-1).reshape(-1, 2))
    wo = view_direction(60.0)

    def fwd(alpha):  # ((wi, pdf), (d wi, d pdf)) on the host: numpy checks, no eager programs
        return jax.device_get(both_modes(alpha, wo, inner)[1])

    _, (d_wi, _) = fwd(0.4)
    h = 1e-6
    fd = (fwd(0.4 + h)[0][0] - fwd(0.4 - h)[0][0]) / (2 * h)
    np.testing.assert_allclose(d_wi, fd, rtol=1e-5, atol=1e-7)


def test_beckmann_slope_inversion_reaches_float64_resolution():
    """The fixed Newton count of the Beckmann VNDF inverts the visible-slope CDF exactly."""
    theta = np.deg2rad([0.0, 1e-3, 1.0, 10.0, 30.0, 47.0, 60.0, 80.0, 89.0, 89.999])
    u = np.concatenate([np.linspace(0.0, 1.0, 501, endpoint=False),
                        [1e-9, 1e-6, 1 - 1e-6, 1 - 1e-9]])

    @jax.jit  # the inversion and its check in one program (eagerly: one per operation)
    def residual(theta, u):
        c, s = jnp.cos(theta)[:, None], jnp.sin(theta)[:, None]
        x = sampling._beckmann_visible_slope_x(c, s, u[None, :],
                                               sampling.BECKMANN_VNDF_ITERATIONS)
        x_hi = jnp.minimum(jnp.where(s > 0, c / jnp.where(s > 0, s, 1.0), 26.0), 26.0)

        def cdf(t):
            return c * 0.5 * math.sqrt(math.pi) * erfc(-t) + 0.5 * s * jnp.exp(-t * t)

        return jnp.abs(cdf(x) / cdf(x_hi) - u[None, :])

    assert float(residual(theta, u).max()) < 1e-13


# ----------------------------------------------------------------------------- Model API


def test_model_sample_accepts_uniforms_and_keys():
    model = microfit.Model(ndf="ggx")
    params = model.params(alpha=0.2, f0=0.9)
    wo = view_direction(40.0)
    wi, pdf = model.sample(params, wo, jax.random.key(0), shape=(4, 11))
    assert wi.shape == (4, 11, 3) and pdf.shape == (4, 11)
    wi_b, pdf_b = model.sample(params, jnp.broadcast_to(wo, (11, 3)), jax.random.PRNGKey(1))
    assert wi_b.shape == (11, 3) and pdf_b.shape == (11,)
    u = uniforms(2, 11)
    wi_u, pdf_u = model.sample(params, wo, u)
    assert wi_u.shape == (11, 3)
    np.testing.assert_allclose(pdf_u, model.pdf(params, wi_u, wo), rtol=1e-12)
    # Deterministic in u.
    np.testing.assert_array_equal(model.sample(params, wo, u)[0], wi_u)


def test_model_sample_rejects_unknown_sampling():
    model = microfit.Model(ndf="beckmann")
    params = model.params(alpha=0.2, f0=0.9)
    with pytest.raises(ValueError, match="unknown sampling"):
        model.sample(params, view_direction(10.0), jnp.zeros(2), sampling="bogus")
    with pytest.raises(ValueError, match="vndf-caps"):
        model.pdf(params, view_direction(10.0), view_direction(20.0), sampling="vndf-caps")


def test_model_rotation_matches_rotated_frame():
    """Sampling an anisotropic model with rotation = sampling the unrotated one, rotated."""
    model = microfit.Model(ndf="ggx", anisotropic=True)
    rot = 0.6
    p_rot = model.params(alpha_x=0.4, alpha_y=0.1, rotation=rot, f0=1.0)
    p0 = model.params(alpha_x=0.4, alpha_y=0.1, rotation=0.0, f0=1.0)
    wo = view_direction(50.0, 75.0)
    u = uniforms(4, 100)
    rotate_z = jax.jit(microfit.frames.rotate_z)  # one program per shape, not per operation
    wi_rot, pdf_rot = model.sample(p_rot, wo, u)
    wi0, pdf0 = model.sample(p0, rotate_z(wo, -rot), u)
    np.testing.assert_allclose(wi_rot, rotate_z(wi0, rot), atol=1e-12)
    np.testing.assert_allclose(pdf_rot, pdf0, rtol=1e-10)


@pytest.mark.parametrize("ndf", ["ggx", "beckmann"])
def test_vndf_weight_is_g2_over_g1(ndf):
    """With F = 1, f cos(theta_i) / pdf_vndf = G2(wi, wo) / G1(wo) (Heitz 2018, sec. 2)."""
    model = microfit.Model(ndf=ndf)
    params = model.params(alpha=0.6, f0=1.0)
    wo = view_direction(75.0)
    wi, pdf = model.sample(params, wo, uniforms(5, 2000))
    f = model.eval(params, wi, jnp.broadcast_to(wo, wi.shape))[..., 0]

    @jax.jit  # one program, not one eager dispatch (and compilation) per operation
    def weights(f, wi, pdf):
        ok = pdf > 0
        weight = jnp.where(ok, f * wi[..., 2] / jnp.where(ok, pdf, 1.0), 0.0)
        expected = microfit.masking.G_smith_correlated(wi, wo, 0.6, ndf=ndf) / _ndf.G1(
            wo, 0.6, ndf=ndf
        )
        return ok, weight, expected

    ok, weight, expected = jax.device_get(weights(f, wi, pdf))  # numpy indexing below
    np.testing.assert_allclose(weight[ok], expected[ok], rtol=1e-9)
    assert float(weight.max()) <= 1.0 + 1e-12
