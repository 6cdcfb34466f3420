"""Directional albedo table, its interpolation, EXR export, and multiple-scattering compensation."""

from __future__ import annotations

import subprocess
import sys
from functools import lru_cache, partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import microfit
from microfit import energy
from microfit.frames import spherical_to_vector

import chi2
from helpers import directional_albedo, sph
from helpers import fresnel_complex

pytestmark = pytest.mark.precision("float64")

NDFS = ("ggx", "beckmann")


def _wo(mu):
    """numpy (sqrt is correctly rounded in both): no eager programs."""
    mu = np.asarray(mu, dtype=float)
    return np.stack([np.sqrt(1.0 - mu * mu), np.zeros_like(mu), mu], axis=-1)


# ----------------------------------------------------------------------------- the table


def test_shipped_table_shape_axes_and_metadata():
    lut = energy.load_lut()
    assert set(lut.E) == set(NDFS)
    for name in NDFS:
        assert lut.E[name].shape == (lut.r.size, lut.mu.size)
        assert lut.E[name].shape[0] >= 32 and lut.E[name].shape[1] >= 32
        assert np.all((lut.E[name] > 0) & (lut.E[name] <= 1.0 + 1e-12))
        np.testing.assert_array_equal(lut.E[name][0], 1.0)  # r = 0: the mirror
        assert lut.E_avg[name].shape == lut.r.shape
        # The error estimates of scripts/make_albedo_lut.py --check travel with the table
        # (provenance only: the accuracy is tested against independent quadratures below).
        assert lut.meta[f"err_quad_{name}"].shape == lut.E[name].shape
        assert lut.meta[f"err_interp_{name}"].shape == (lut.r.size - 1, lut.mu.size - 1)
    np.testing.assert_allclose(np.sqrt(lut.mu), np.linspace(0, 1, lut.mu.size), atol=1e-15)
    np.testing.assert_allclose(lut.r, np.linspace(0, 1, lut.r.size), atol=1e-15)
    assert "height-correlated" in lut.meta["masking"]


#: Documented accuracy of the table (benchmarks/results/energy.md, "The albedo table"):
#: quadrature error at the nodes (max; 256 vs 1024 points per axis) and interpolation error
#: at the cell centres with mu >= 0.1 and alpha >= 0.05 (max).
LUT_QUAD_ERR = {"ggx": 1.2e-4, "beckmann": 1.2e-5}
LUT_INTERP_ERR = {"ggx": 2.0e-4, "beckmann": 2.8e-4}


@pytest.mark.parametrize("ndf", NDFS)
def test_table_reproduces_from_its_quadrature(ndf):
    """The shipped numbers are the deterministic quadrature of the script (a few cells), and
    that quadrature agrees with twice its resolution within the documented error."""
    lut = energy.load_lut()
    order = int(lut.meta["order"])
    cells = [(1, 0), (5, 3), (12, 20), (31, 31), (20, 7), (31, 1)]  # len QUAD_BATCH
    j, i = np.array(cells).T
    values = energy.albedo_quadrature(lut.mu[i], lut.r[j] ** 2, ndf=ndf, n=order)
    np.testing.assert_allclose(values, lut.E[ndf][j, i], rtol=0, atol=1e-12)
    np.testing.assert_allclose(energy.average_albedo(lut.E[ndf]), lut.E_avg[ndf], atol=1e-14)
    j, i = j[1:4], i[1:4]  # three interior cells at twice the order (the costly part)
    finer = energy.albedo_quadrature(lut.mu[i], lut.r[j] ** 2, ndf=ndf, n=2 * order)
    assert np.max(np.abs(finer - lut.E[ndf][j, i])) < LUT_QUAD_ERR[ndf]


@pytest.mark.parametrize("ndf", NDFS)
def test_interpolated_table_against_an_independent_quadrature(ndf):
    """At cell centres (mu >= 0.1, alpha >= 0.05, every third), the interpolated table equals
    a slope-space Gauss-Legendre integral of Model.eval (tests/helpers.py: a different rule
    from the table's visible-normal warp) within the documented interpolation error plus
    that rule's own error, estimated per cell as |E(128 nodes) - E(64 nodes)|."""
    lut = energy.load_lut()
    s = 0.5 * (np.sqrt(lut.mu[1:]) + np.sqrt(lut.mu[:-1]))
    r = 0.5 * (lut.r[1:] + lut.r[:-1])
    mus, alphas = (s * s)[s * s >= 0.1][::3], (r * r)[r * r >= 0.05][::3]
    model = microfit.Model(ndf=ndf)
    wos = sph(np.arccos(mus), 0.0)
    worst = 0.0
    for alpha in alphas:
        params = model.params(alpha=alpha, f0=1.0)
        fine = directional_albedo(model, params, wos, alpha, n=128)[:, 0]
        coarse = directional_albedo(model, params, wos, alpha, n=64)[:, 0]
        table = np.asarray(energy.albedo(mus, alpha, ndf=ndf))
        excess = np.abs(table - fine) - (LUT_INTERP_ERR[ndf] + np.abs(fine - coarse))
        worst = max(worst, float(excess.max()))
    assert worst <= 0.0, f"{ndf}: interpolation error exceeds its bound by {worst:.2e}"


#: Cells per albedo_quadrature call at the table's order: the brute-force check pads its
#: three to the table test's six, so both run one compiled program.
QUAD_BATCH = 6


def _cos_weighted(model):
    """``(params, wo, wi) -> f(wi, wo) max(cos(theta_i), 0)`` per channel, ONE program for
    every case (eagerly: one per operation and shape)."""

    @jax.jit
    def cos_weighted(params, wo, wi):
        f = model.eval(params, wi, jnp.broadcast_to(wo, wi.shape))
        return f * jnp.maximum(wi[..., 2], 0.0)[..., None]

    return cos_weighted


def test_albedo_agrees_with_brute_force_hemisphere_integral():
    """E from the visible-normal quadrature equals an adaptive integral of Model.eval."""
    model = microfit.Model(ndf="ggx")
    cases = [(0.5, 1.0), (1.0, 1.0), (0.5, 0.25)]
    mus, alphas = (np.resize(v, QUAD_BATCH) for v in zip(*cases))
    quads = np.asarray(energy.albedo_quadrature(mus, alphas, ndf="ggx", n=256))
    cos_weighted = _cos_weighted(model)
    for (mu, alpha), quad in zip(cases, quads):
        params = model.params(alpha=alpha, f0=1.0)
        wo = _wo(mu)

        def integrand(wi, params=params, wo=wo):
            return np.asarray(cos_weighted(params, wo, wi))[..., 0]

        brute = chi2.cell_probabilities(integrand, n_theta=20, n_phi=40, tol=1e-9).sum()
        assert abs(brute - quad) < 2e-5, (mu, alpha, brute, quad)


def test_published_ggx_albedo_figures():
    """~0.86 at r = 0.5 and ~0.45 at r = 1 (mu_o = 0.5, F0 = 1): r is alpha = r^2."""
    assert abs(float(energy.albedo(0.5, 0.5**2, ndf="ggx")) - 0.86) < 0.01
    assert abs(float(energy.albedo(0.5, 1.0, ndf="ggx")) - 0.45) < 0.01
    # With alpha = r the figure at r = 0.5 would be far off.
    assert abs(float(energy.albedo(0.5, 0.5, ndf="ggx")) - 0.86) > 0.05


# ----------------------------------------------------------------------------- interpolation


@pytest.mark.parametrize("ndf", NDFS)
def test_interpolation_is_exact_at_the_nodes(ndf):
    lut = energy.load_lut()
    # mu = 0 and alpha = 0 are clamped to COS_MIN and ALPHA_MIN: skip that row and column.
    j, i = np.meshgrid(np.arange(1, lut.r.size), np.arange(1, lut.mu.size), indexing="ij")
    values = energy.albedo(lut.mu[i], lut.r[j] ** 2, ndf=ndf)
    np.testing.assert_allclose(values, lut.E[ndf][j, i], atol=1e-12)
    avg = energy.albedo_avg(lut.r[1:] ** 2, ndf=ndf)
    np.testing.assert_allclose(avg, lut.E_avg[ndf][1:], atol=1e-12)


@pytest.mark.parametrize("ndf", NDFS)
def test_interpolation_gradients_match_finite_differences(ndf):
    points = [(0.05, 0.02), (0.3, 0.1), (0.5, 0.25), (0.77, 0.6), (0.93, 0.97), (0.2, 1e-3)]
    # Both gradients in one program (two programs cost more: XLA:CPU's per-program cost).
    grads = jax.jit(lambda m, a: (
        jax.grad(lambda m, a: energy.albedo(m, a, ndf=ndf), argnums=(0, 1))(m, a),
        jax.grad(lambda a: energy.albedo_avg(a, ndf=ndf))(a)))
    h = 1e-6
    for mu, alpha in points:
        (g_mu, g_alpha), g_avg = grads(mu, alpha)
        e, e_avg = (lambda m, a: float(energy.albedo(m, a, ndf=ndf))), (  # noqa: E731
            lambda a: float(energy.albedo_avg(a, ndf=ndf)))  # host floats: no eager programs
        fd_mu = (e(mu + h, alpha) - e(mu - h, alpha)) / (2 * h)
        ha = h * alpha
        fd_alpha = (e(mu, alpha + ha) - e(mu, alpha - ha)) / (2 * ha)
        fd_avg = (e_avg(alpha + ha) - e_avg(alpha - ha)) / (2 * ha)
        np.testing.assert_allclose(g_mu, fd_mu, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(g_alpha, fd_alpha, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(g_avg, fd_avg, rtol=1e-5, atol=1e-6)


def test_interpolation_gradient_is_continuous_across_a_node():
    """Catmull-Rom is C1: the one-sided slopes at a node agree."""
    lut = energy.load_lut()
    mu_node = float(lut.mu[10])
    g = jax.grad(lambda m: energy.albedo(m, 0.3))
    np.testing.assert_allclose(g(mu_node - 1e-9), g(mu_node + 1e-9), rtol=1e-5)


# ----------------------------------------------------------------------------- furnace

FURNACE_ALPHAS = (0.05, 0.1, 0.2, 0.35, 0.5, 0.75, 1.0)
FURNACE_MUS = (0.1, 0.2, 0.35, 0.5, 0.75, 1.0)


#: Order of the furnace quadrature on the grid: at 64 points its own error reached 3.5e-4
#: (single scattering at 64 vs 128 points), at 128 the furnace is within 1.8e-4 (GGX) and
#: 4e-5 (Beckmann) of 1 on this grid (measured).
FURNACE_ORDER = 128


def _furnace_runs(ndf):
    """The furnace tests' runs of one NDF: ``{name: (f0, order, mus, alphas)}``."""
    mus, alphas = np.meshgrid(FURNACE_MUS, FURNACE_ALPHAS)
    tabulated = np.asarray([(m, a) for n, a, m in TABULATED_FURNACE if n == ndf]).T
    runs = {"grid": (np.ones(1), FURNACE_ORDER, mus.ravel(), alphas.ravel()),
            "tabulated": (np.ones(1), 96, *tabulated)}  # 96: directional_reflectance's default
    if ndf == "ggx":
        runs["coloured"] = (np.asarray([0.95, 0.6, 0.1]), 64, np.asarray([0.3, 0.7, 1.0]),
                            np.asarray([1.0, 0.5, 0.2]))
    return runs


@lru_cache(maxsize=None)
def _furnaces(ndf):
    """``{name: (total, single scattering)}`` of :func:`_furnace_runs`: directional reflectance
    with compensation, every run of the NDF in ONE compiled program (one program per run
    compiles slower in all: XLA:CPU's per-program cost)."""
    model = microfit.Model(ndf=ndf, multiscatter=True)
    runs = _furnace_runs(ndf)

    @jax.jit
    def every_run(args):
        out = {}
        for name, (f0, mus, alphas) in args.items():
            def one(mu, alpha, f0=f0, order=runs[name][1]):
                return energy.directional_reflectance(
                    model, {"alpha": alpha, "f0": f0}, mu, order=order, split=True
                )

            spec, rest = jax.vmap(one)(mus, alphas)
            out[name] = (spec + rest, spec)
        return out

    args = {name: tuple(jnp.asarray(v, float) for v in (f0, mus, alphas))
            for name, (f0, _, mus, alphas) in runs.items()}
    return jax.device_get(every_run(args))


@pytest.mark.parametrize("ndf", NDFS)
def test_white_furnace_with_compensation(ndf):
    """F0 = 1: integral of (f_spec + f_ms) cos(theta_i) is 1 within 2e-4 on a 7 x 6 grid."""
    mus, alphas = np.meshgrid(FURNACE_MUS, FURNACE_ALPHAS)
    total, single = (v[:, 0].reshape(mus.shape) for v in _furnaces(ndf)["grid"])
    assert np.max(np.abs(total - 1.0)) < 2e-4, np.round(total, 5)
    # ... and the compensation matters: without it, rough surfaces lose far more than 1 %.
    assert single.min() < 0.5
    # The single-scattering part is the albedo of the table, within its documented
    # interpolation error (2.8e-4).
    np.testing.assert_allclose(single, energy.albedo(mus, alphas, ndf=ndf), atol=2.8e-4)


#: The tabulated furnace cases of benchmarks/results/energy.md: (ndf, alpha, mu_o).
TABULATED_FURNACE = [(n, a, m) for n in NDFS for a, m in
                     [(1.0, 0.5), (1.0, 1.0), (0.25, 0.5), (0.25, 1.0), (0.05, 0.1), (1.0, 0.1),
                      (0.5, 0.3)]]


@pytest.mark.parametrize("ndf", NDFS)
def test_tabulated_furnace_is_one_to_four_decimals(ndf):
    """BENCHMARKS.md: "with Kulla-Conty compensation the furnace is 1.0000 +- 1e-4 on the
    tabulated cases" (energy.md, directional_reflectance at its default order), asserted at
    the claim's 1e-4 (measured worst: 7.5e-5 GGX, 9.2e-5 Beckmann)."""
    total, _ = _furnaces(ndf)["tabulated"]
    assert np.max(np.abs(total[:, 0] - 1.0)) <= 1e-4, np.round(total[:, 0], 5)


def test_directional_reflectance_matches_brute_force():
    """The furnace quadrature against an adaptive hemisphere integral of Model.eval."""
    model = microfit.Model(ndf="ggx", multiscatter=True, diffuse=True)
    params = model.params(alpha=0.6, f0=[1.0, 0.4], diffuse_albedo=0.3)
    mu = 0.45
    wo = _wo(mu)
    cos_weighted = _cos_weighted(model)
    for ch in range(2):
        def integrand(wi, ch=ch):
            return np.asarray(cos_weighted(params, wo, wi))[..., ch]

        brute = chi2.cell_probabilities(integrand, n_theta=20, n_phi=40, tol=1e-9).sum()
        quad = float(energy.directional_reflectance(model, params, mu)[ch])
        assert abs(brute - quad) < 1e-4, (ch, brute, quad)


def test_coloured_furnace_stays_below_one_and_above_single_scattering():
    """f0 = (0.95, 0.6, 0.1) at (mu, alpha) = (0.3, 1), (0.7, 0.5), (1, 0.2), order 64."""
    total, single = _furnaces("ggx")["coloured"]
    assert np.all(total <= 1.0) and np.all(total > single), (total, single)


def test_fresnel_averages():
    f0 = jnp.asarray([0.04, 0.5, 0.9])
    closed = energy.fresnel_avg_schlick(f0)
    numeric = jax.jit(  # one program (eagerly: one per operation)
        lambda f0: energy.fresnel_avg(lambda mu: microfit.fresnel.schlick(mu[:, None], f0)))(f0)
    np.testing.assert_allclose(numeric, closed, rtol=1e-13)
    np.testing.assert_allclose(energy.fresnel_ms(1.0, jnp.asarray([0.3, 0.9])), 1.0, rtol=1e-15)


def _f_avg_reference(n_complex):
    """``2 integral_0^1 R(mu) mu dmu`` of the complex-arithmetic Fresnel equations
    (tests/core/test_fresnel.py), by scipy's adaptive quadrature."""
    from scipy.integrate import quad

    value, err = quad(lambda mu: 2.0 * mu * float(fresnel_complex(mu, n_complex)), 0.0, 1.0,
                      epsabs=1e-13, epsrel=1e-12)
    assert err < 1e-10
    return value


@pytest.mark.parametrize("fresnel, kw, n_complex", [
    ("conductor", dict(eta=0.2, k=3.0), 0.2 + 3.0j),
    ("conductor", dict(eta=1.1, k=1.3), 1.1 + 1.3j),
    ("dielectric", dict(eta=1.5), 1.5),
])
def test_conductor_and_dielectric_F_avg_against_a_reference(fresnel, kw, n_complex):
    """Conductor and dielectric models take F_avg by quadrature of their own Fresnel term: the
    compensation lobe of the model (multiscatter on minus off) is f_ms F_ms(F_avg, E_avg)
    with F_avg of an independent reference (scipy quad of the complex Fresnel equations)."""
    f_avg = _f_avg_reference(n_complex)
    if fresnel == "dielectric":
        assert f_avg == pytest.approx(0.0918, abs=1e-4)  # the textbook figure for n = 1.5
    alpha = 0.5
    on = microfit.Model(fresnel=fresnel, multiscatter=True)
    off = microfit.Model(fresnel=fresnel)
    lobe, expected = _compensation_lobe(fresnel)(on.params(alpha=alpha, **kw),
                                                 off.params(alpha=alpha, **kw), alpha, f_avg)
    np.testing.assert_allclose(lobe[:, 0], expected, rtol=1e-10)


@lru_cache(maxsize=None)
def _compensation_lobe(fresnel):
    """``(on, off, alpha, F_avg) -> (lobe, f_ms F_ms)`` at 16 random pairs, one compiled
    program per Fresnel (the eager form ran one per operation and model)."""
    on = microfit.Model(fresnel=fresnel, multiscatter=True)
    off = microfit.Model(fresnel=fresnel)
    wi, wo = _random_pairs(16, key=5)

    @jax.jit
    def lobe_and_expected(p_on, p_off, alpha, f_avg, wi, wo):
        lobe = on.eval(p_on, wi, wo) - off.eval(p_off, wi, wo)
        e_avg = energy.albedo_avg(alpha, ndf="ggx")
        expected = (energy.f_ms(wi[:, 2], wo[:, 2], alpha, ndf="ggx")
                    * energy.fresnel_ms(f_avg, e_avg))
        return lobe, expected

    return partial(lobe_and_expected, wi=wi, wo=wo)


# ----------------------------------------------------------------------------- model properties


def _random_pairs(n, key=0):
    """``n`` pairs of directions uniform on the upper hemisphere (numpy: a jax.random draw
    compiles once per shape)."""
    wi, wo = np.random.default_rng(key).normal(size=(2, n, 3))
    wi = wi / np.linalg.norm(wi, axis=-1, keepdims=True) * np.sign(wi[:, 2:])
    wo = wo / np.linalg.norm(wo, axis=-1, keepdims=True) * np.sign(wo[:, 2:])
    return jnp.asarray(wi), jnp.asarray(wo)


MS_CONFIGS = [
    dict(ndf="ggx", anisotropic=False, fresnel="schlick"),
    dict(ndf="ggx", anisotropic=True, fresnel="conductor"),
    dict(ndf="beckmann", anisotropic=False, fresnel="conductor"),
    dict(ndf="beckmann", anisotropic=True, fresnel="schlick"),
]


def _ms_params(model):
    colours = {"f0": [0.9, 0.5, 0.2]} if model.fresnel == "schlick" else {"eta": 0.3, "k": 2.5}
    if model.anisotropic:
        return model.params(alpha_x=0.6, alpha_y=0.15, rotation=0.4, **colours)
    return model.params(alpha=0.4, **colours)


@lru_cache(maxsize=None)
def _both_ways():
    """``[(f(wi, wo), f(wo, wi))]`` of every MS_CONFIGS model (Model.eval) at 500 random pairs,
    ONE compiled program for all of them (XLA:CPU's per-program cost)."""
    models = [microfit.Model(multiscatter=True, **c) for c in MS_CONFIGS]
    wi, wo = _random_pairs(500)

    @jax.jit
    def every_model(sets, wi, wo):
        return [(m.eval(p, wi, wo), m.eval(p, wo, wi)) for m, p in zip(models, sets)]

    return jax.device_get(every_model([_ms_params(m) for m in models], wi, wo))


@pytest.mark.parametrize("config", MS_CONFIGS, ids=lambda c: "-".join(map(str, c.values())))
def test_multiscatter_is_reciprocal(config):
    forward, backward = _both_ways()[MS_CONFIGS.index(config)]
    np.testing.assert_allclose(forward, backward, rtol=1e-11)


NAN_CASES = [(c, "float64") for c in MS_CONFIGS] + [(MS_CONFIGS[0], "float32"),
                                                     (MS_CONFIGS[3], "float32")]


NAN_ALPHAS = (1e-4, 1e-3, 0.05, 0.5, 1.0)


@lru_cache(maxsize=None)
def _nan_free_results(dtype):
    """``{MS_CONFIGS index: [(total, grads) per alpha of NAN_ALPHAS]}`` of the cases of a dtype,
    from ONE compiled program holding every configuration's value_and_grad (one program per
    configuration compiles slower in all: XLA:CPU's per-program cost)."""
    indices = [MS_CONFIGS.index(c) for c, d in NAN_CASES if d == dtype]
    models = [microfit.Model(multiscatter=True, **MS_CONFIGS[i]) for i in indices]
    thetas = np.array([0.0, 0.5, 1.2, 1.5, np.pi / 2 - 1e-7, np.pi / 2, 1.7])
    t_i, t_o, p = np.meshgrid(thetas, thetas, [0.0, 2.0], indexing="ij")
    to_vector = jax.jit(spherical_to_vector)  # one program per shape, not one per operation
    wi = to_vector(t_i.reshape(-1), p.reshape(-1))
    wo = to_vector(t_o.reshape(-1), np.full(t_o.size, 0.3))
    wi, wo = wi.astype(dtype), wo.astype(dtype)
    value_and_grads = [jax.value_and_grad(lambda prm, m=m: jnp.sum(m.eval(prm, wi, wo)))
                       for m in models]
    every_config = jax.jit(lambda sets: [f(prm) for f, prm in zip(value_and_grads, sets)])
    results = {i: [] for i in indices}
    for alpha in NAN_ALPHAS:
        sets = [jax.tree_util.tree_map(
            lambda v: jnp.asarray(v, dtype),
            _ms_params(model) | (
                {"alpha_x": alpha, "alpha_y": alpha / 2} if model.anisotropic else {"alpha": alpha}
            ),
        ) for model in models]
        for i, out in zip(indices, jax.device_get(every_config(sets))):
            results[i].append(out)
    return results


@pytest.mark.parametrize(
    "config, dtype", NAN_CASES, ids=["-".join(map(str, c.values())) + "-" + d for c, d in NAN_CASES]
)
def test_multiscatter_values_and_gradients_are_nan_free(config, dtype):
    """A stress grid: alpha from 1e-4 to 1, cosines down to 1e-7, pairs below the horizon."""
    results = _nan_free_results(dtype)[MS_CONFIGS.index(config)]
    for alpha, (total, grads) in zip(NAN_ALPHAS, results, strict=True):
        assert bool(np.isfinite(total)), alpha  # a sum: finite iff every value is
        for name, g in grads.items():
            assert bool(np.all(np.isfinite(g))), (alpha, name)


def test_multiscatter_gradient_matches_finite_differences():
    model = microfit.Model(ndf="ggx", multiscatter=True)
    wi, wo = _random_pairs(50, key=3)
    base = model.params(alpha=0.37, f0=[0.8, 0.3, 0.6])

    def loss(alpha, f0):
        return jnp.sum(model.eval({"alpha": alpha, "f0": f0}, wi, wo))

    h = 1e-6
    e0 = np.asarray([1.0, 0.0, 0.0])
    alpha, f0 = float(base["alpha"]), np.asarray(base["f0"])
    # Rows: the base point, then alpha +- h, then f0[0] +- h: one program gives the gradient
    # (row 0) and the values of the finite differences.
    alphas = np.asarray([alpha, alpha + h, alpha - h, alpha, alpha])
    f0s = np.stack([f0, f0, f0, f0 + h * e0, f0 - h * e0])
    values, (g_alpha, g_f0) = jax.jit(jax.vmap(jax.value_and_grad(loss, argnums=(0, 1))))(
        alphas, f0s)
    fd_alpha = (values[1] - values[2]) / (2 * h)
    np.testing.assert_allclose(g_alpha[0], fd_alpha, rtol=1e-6)
    fd_f0 = (values[3] - values[4]) / (2 * h)
    np.testing.assert_allclose(g_f0[0, 0], fd_f0, rtol=1e-6)


def test_multiscatter_needs_correlated_masking():
    with pytest.raises(ValueError, match="smith-correlated"):
        microfit.Model(multiscatter=True, masking="smith-separable")


def test_model_without_compensation_never_loads_the_table():
    """In a fresh interpreter: evaluating, sampling and differentiating a model with
    multiscatter=False leaves the table unread; the first multiscatter=True model reads it."""
    code = """
import jax, jax.numpy as jnp, sys
jax.config.update("jax_enable_x64", True)
import microfit
from microfit import energy
opened = []
import builtins, io
real_open = io.open
def spy(file, *a, **k):
    opened.append(str(file))
    return real_open(file, *a, **k)
builtins.open = io.open = spy
w = jnp.asarray([[0.3, 0.1, 0.9], [0.0, 0.6, 0.8]])
m = microfit.Model(ndf="beckmann", anisotropic=True)
p = m.params(alpha=0.3, f0=1.0)
m.eval(p, w, w[::-1]); m.sample(p, w, jax.random.key(0)); m.pdf(p, w, w[::-1])
jax.grad(lambda a: m.eval(p | {"alpha_x": a}, w, w).sum())(0.3)
assert energy.load_lut.cache_info().currsize == 0, "LUT loaded"
assert not any(energy.LUT_FILE in f for f in opened), opened
assert "OpenEXR" not in sys.modules
m = microfit.Model(multiscatter=True)
m.eval(m.params(alpha=0.3, f0=1.0), w, w)
assert energy.load_lut.cache_info().currsize == 1
assert any(energy.LUT_FILE in f for f in opened), opened
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


# ----------------------------------------------------------------------------- OpenEXR


def test_exr_round_trip(tmp_path):
    from microfit.io import exr

    lut = energy.load_lut()
    path = exr.export_lut(tmp_path / "albedo.exr")
    back = exr.load_lut_exr(path)
    for name in NDFS:
        np.testing.assert_allclose(back.E[name], lut.E[name], rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(back.E_avg[name], lut.E_avg[name], rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(back.mu, lut.mu, atol=1e-15)
    assert "s[i]^2" in back.meta["axes"]
    assert "height-correlated" in back.meta["masking"]
    with pytest.raises(FileExistsError):
        exr.export_lut(path)
    exr.export_lut(path, force=True)
    (tmp_path / "other.exr").write_bytes(b"not an exr")
    with pytest.raises(OSError):
        exr.load_lut_exr(tmp_path / "other.exr")


@pytest.mark.parametrize("ndf", ["ggx", "beckmann"])
def test_albedo_never_leaves_unit_interval(ndf):
    """The interpolation overshot 1 by up to 3.4e-4 where E -> 1 (found by the full
    ``microfit stress`` grid at mu = 0.01 and alpha -> 0); an albedo is clamped to [0, 1]."""
    mu = jnp.asarray(np.geomspace(1e-7, 1.0, 64)[:, None])
    alpha = jnp.asarray(np.concatenate([[0.0], np.geomspace(1e-6, 1.0, 63)])[None, :])
    e = np.asarray(energy.albedo(mu, alpha, ndf=ndf))
    e_avg = np.asarray(energy.albedo_avg(alpha[0], ndf=ndf))
    assert np.all((e >= 0) & (e <= 1)) and np.all((e_avg >= 0) & (e_avg <= 1))
    assert np.asarray(energy.albedo(0.01, 1e-4, ndf=ndf)) <= 1.0
    assert np.asarray(energy.albedo(0.01, 0.0, ndf=ndf)) <= 1.0
