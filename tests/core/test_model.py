"""The Model: API edge, shapes, jit/vmap, reciprocity, gradients, static configuration,
white furnace."""

import math
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import microfit
from helpers import (
    CONFIG_IDS,
    CONFIGS,
    count_primitives,
    directional_albedo,
    make_model_and_params,
    random_direction_pairs,
    sph,
)

pytestmark = pytest.mark.precision("float64")

# ============================================================================ API edge


@pytest.mark.parametrize(
    "field, bad, valid",
    [
        ("ndf", "phong", ("ggx", "beckmann")),
        ("masking", "smith",
         ("smith-correlated", "smith-separable", "schlick-direct", "schlick-ibl")),
        ("fresnel", "metal", ("schlick", "conductor", "dielectric")),
        ("roughness_convention", "cubic", ("squared", "linear")),
    ],
)
def test_unknown_config_value_lists_the_valid_ones(field, bad, valid):
    with pytest.raises(ValueError) as info:
        microfit.Model(**{field: bad})
    message = str(info.value)
    assert bad in message
    for name in valid:
        assert repr(name) in message


@pytest.mark.parametrize("flag", ["anisotropic", "diffuse"])
def test_flags_must_be_booleans(flag):
    with pytest.raises(ValueError, match=flag):
        microfit.Model(**{flag: "yes"})


def test_model_is_hashable_and_equal_by_value():
    a = microfit.Model(ndf="beckmann", diffuse=True)
    b = microfit.Model(ndf="beckmann", diffuse=True)
    assert a == b and hash(a) == hash(b)
    assert a != microfit.Model(ndf="beckmann")


@pytest.mark.parametrize(
    "model_kw, params_kw, match",
    [
        # missing
        ({}, dict(f0=0.5), "missing roughness"),
        ({}, dict(alpha=0.3), "missing parameter.*f0"),
        ({"fresnel": "conductor"}, dict(alpha=0.3, eta=0.2), "missing parameter.*k"),
        ({"diffuse": True}, dict(alpha=0.3, f0=0.5), "missing parameter.*diffuse_albedo"),
        ({"anisotropic": True}, dict(alpha_x=0.3, f0=0.5), "alpha_x and alpha_y"),
        # contradictory
        ({}, dict(alpha=0.3, roughness=0.5, f0=0.5), "not both"),
        ({"anisotropic": True}, dict(alpha=0.3, alpha_x=0.3, alpha_y=0.2, f0=0.5), "not both"),
        ({}, dict(alpha_x=0.3, alpha_y=0.2, f0=0.5), "anisotropic=True"),
        ({"diffuse": True}, dict(alpha=0.3, f0=[0.5, 0.4, 0.3], diffuse_albedo=[0.1, 0.2]),
         "channel"),
        # unused
        ({}, dict(alpha=0.3, f0=0.5, rotation=0.2), "rotation"),
        ({}, dict(alpha=0.3, f0=0.5, eta=1.5), "eta is not a parameter"),
        ({"fresnel": "conductor"}, dict(alpha=0.3, eta=0.2, k=3.0, f90=1.0), "f90 is not"),
        ({"fresnel": "dielectric"}, dict(alpha=0.3, eta=1.5, k=0.1), "k is not"),
        ({}, dict(alpha=0.3, f0=0.5, diffuse_albedo=0.2), "diffuse_albedo is not"),
        # out of range / not finite / wrong shape
        ({}, dict(alpha=1.5, f0=0.5), "alpha"),
        ({}, dict(alpha=-0.1, f0=0.5), "alpha"),
        ({}, dict(roughness=1.2, f0=0.5), "alpha"),
        ({}, dict(alpha=0.3, f0=1.2), "f0"),
        ({}, dict(alpha=0.3, f0=float("nan")), "f0"),
        ({"fresnel": "dielectric"}, dict(alpha=0.3, eta=0.0), "eta"),
        ({"fresnel": "conductor"}, dict(alpha=0.3, eta=0.2, k=-1.0), "k"),
        ({"anisotropic": True}, dict(alpha=0.3, rotation=float("inf"), f0=0.5), "rotation"),
        ({}, dict(alpha=[0.1, 0.2], f0=0.5), "scalar"),
        ({}, dict(alpha=0.3, f0=[[0.5]]), "1-d"),
    ],
)
def test_params_rejects_bad_input(model_kw, params_kw, match):
    model = microfit.Model(**model_kw)
    with pytest.raises(ValueError, match=match):
        model.params(**params_kw)


def test_params_names_and_conventions():
    iso = microfit.Model()
    p = iso.params(roughness=0.5, f0=[0.9, 0.6, 0.5])
    assert set(p) == {"alpha", "f0"} and float(p["alpha"]) == pytest.approx(0.25)
    lin = microfit.Model(roughness_convention="linear").params(roughness=0.5, f0=0.9)
    assert float(lin["alpha"]) == pytest.approx(0.5)
    aniso = microfit.Model(anisotropic=True, diffuse=True, fresnel="conductor")
    q = aniso.params(roughness_x=0.6, roughness_y=0.3, eta=0.2, k=3.0, diffuse_albedo=0.1)
    assert set(q) == set(aniso.param_names) == {"alpha_x", "alpha_y", "rotation", "eta", "k",
                                                "diffuse_albedo"}
    assert float(q["alpha_x"]) == pytest.approx(0.36) and float(q["alpha_y"]) == pytest.approx(0.09)
    assert float(q["rotation"]) == 0.0
    # an anisotropic model given one alpha is isotropic in value
    one = aniso.params(alpha=0.2, eta=0.2, k=3.0, diffuse_albedo=0.1)
    assert float(one["alpha_x"]) == float(one["alpha_y"]) == pytest.approx(0.2)
    # alpha = 0 is accepted (a mirror, clamped inside the NDF)
    assert float(iso.params(alpha=0.0, f0=0.5)["alpha"]) == 0.0
    assert p["f0"].dtype == jnp.float64
    assert iso.params(alpha=0.3, f0=0.5, dtype=jnp.float32)["f0"].dtype == jnp.float32


# ============================================================================ shapes, jit, vmap


def test_eval_shapes_and_broadcasting():
    model = microfit.Model(diffuse=True)
    wi, wo = random_direction_pairs(1, 12)
    rgb = model.params(alpha=0.2, f0=[0.9, 0.6, 0.5], diffuse_albedo=0.1)
    mono = model.params(alpha=0.2, f0=0.9, diffuse_albedo=0.1)
    assert model.eval(rgb, wi, wo).shape == (12, 3)
    assert model.eval(mono, wi, wo).shape == (12, 1)
    # one direction of each: (3,) -> (C,)
    assert model.eval(rgb, wi[0], wo[0]).shape == (3,)
    # leading dimensions broadcast: (4, 3, 3) against (3, 3) -> (4, 3, C)
    wi_b = wi.reshape(4, 3, 3)
    out = model.eval(rgb, wi_b, wo[:3])
    assert out.shape == (4, 3, 3)
    expected = model.eval(rgb, wi, np.tile(wo[:3], (4, 1))).reshape(4, 3, 3)
    np.testing.assert_allclose(out, expected, rtol=1e-14)
    # the conductor's channels come from eta and k
    cond = microfit.Model(fresnel="conductor")
    assert cond.eval(cond.params(alpha=0.2, eta=[0.2, 0.5, 1.3], k=3.0), wi, wo).shape == (12, 3)
    # a mono and an RGB channel broadcast channel by channel
    np.testing.assert_allclose(model.eval(rgb, wi, wo)[:, 0], model.eval(mono, wi, wo)[:, 0],
                               rtol=1e-14)


def test_eval_under_jit_and_vmap():
    model = microfit.Model(anisotropic=True, diffuse=True)
    wi, wo = random_direction_pairs(2, 16)
    p = model.params(alpha_x=0.4, alpha_y=0.1, rotation=0.3, f0=[0.9, 0.6, 0.5],
                     diffuse_albedo=[0.1, 0.2, 0.3])
    ref = np.asarray(model.eval(p, wi, wo))
    jitted = jax.jit(lambda q, a, b: model.eval(q, a, b))(p, wi, wo)
    np.testing.assert_allclose(jitted, ref, rtol=1e-14)
    # vmap over directions (one pair at a time)
    per_pair = jax.vmap(lambda a, b: model.eval(p, a, b))(jnp.asarray(wi), jnp.asarray(wo))
    np.testing.assert_allclose(per_pair, ref, rtol=1e-14)
    # vmap over a batch of params: a dict of stacked arrays
    sets = [
        model.params(alpha_x=ax, alpha_y=ay, rotation=rot, f0=f0, diffuse_albedo=[0.1, 0.2, 0.3])
        for ax, ay, rot, f0 in [
            (0.4, 0.1, 0.3, [0.9, 0.6, 0.5]),
            (0.05, 0.5, -1.0, [0.2, 0.3, 0.4]),
            (0.2, 0.2, 0.0, [1.0, 1.0, 1.0]),
        ]
    ]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *sets)
    batched = jax.jit(jax.vmap(lambda q: model.eval(q, wi, wo)))(stacked)
    assert batched.shape == (3, 16, 3)
    for i, q in enumerate(sets):
        np.testing.assert_allclose(batched[i], model.eval(q, wi, wo), rtol=1e-13)


def test_zero_below_the_horizon():
    model = microfit.Model(diffuse=True)
    p = model.params(alpha=0.3, f0=0.9, diffuse_albedo=0.5)
    up = sph(0.4, 0.3)
    for below in (sph(math.pi / 2, 1.0) * np.array([1, 1, 0]), sph(2.0, 0.3), sph(math.pi, 0.0)):
        assert np.all(np.asarray(model.eval(p, below, up)) == 0.0)
        assert np.all(np.asarray(model.eval(p, up, below)) == 0.0)


def test_geometry_is_a_named_record_finite_below_the_horizon():
    """:func:`microfit.model.geometry`: a :class:`~microfit.model.Geometry` (a pytree of named
    fields), ``h`` the unit half vector and ``cos_d = wi . h`` of a valid pair, every field
    finite for a pair below the horizon."""
    from microfit.model import Geometry, geometry

    wi, wo = np.stack([sph(0.4, 0.3), sph(2.0, 0.3)]), np.stack([sph(0.9, 2.0), sph(0.4, 0.3)])
    geo = geometry(wi, wo, jnp.float64)
    assert isinstance(geo, Geometry) and np.asarray(geo.valid).tolist() == [True, False]
    h = wi[0] + wo[0]
    h /= np.linalg.norm(h)
    np.testing.assert_allclose([float(c[0]) for c in geo.h], h, rtol=1e-14)
    np.testing.assert_allclose(float(geo.cos_d[0]), wi[0] @ h, rtol=1e-14)
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree_util.tree_leaves(geo))


# ============================================================================ gradients


#: The direction pairs of the reciprocity and gradient tests: both orders of 32 generic pairs.
_WI, _WO = random_direction_pairs(7, 32)
WI, WO = np.concatenate([_WI, _WO]), np.concatenate([_WO, _WI])

#: The most scalar parameters of any configuration (alpha_x, alpha_y, rotation, RGB f0, f90,
#: diffuse_albedo); tangent and perturbation batches are padded to it so that every
#: configuration runs the same shapes.
N_ENTRIES = 12
FD_OFFSETS = (1.0, -1.0, 2.0, -2.0)

# The 96 configurations run eagerly (jax.disable_jit): compiling two programs for each of
# them would take minutes on 2 cores, while eager primitives are compiled once per shape and
# shared by all configurations. The arithmetic is the same IEEE arithmetic as the jitted
# path (XLA:CPU does not reassociate); the jitted path is checked on a covering subset below
# and in test_properties.py / test_stability.py. Each configuration takes ONE eager pass
# (:func:`_eager_pass`, cached): jax.jvp over a batch of parameter sets gives the AD
# derivatives, the finite-difference values and f at the base parameters (the reciprocity
# test's values) together; eager cost is per operation, not per batch row.


def _entries(params):
    return [(name, idx) for name, value in params.items() for idx in np.ndindex(value.shape)]


def _steps(params):
    return [1e-6 * max(abs(float(params[n][i])), 0.1) for n, i in _entries(params)]


def _stack(dicts):
    return {k: np.stack([d[k] for d in dicts]) for k in dicts[0]}


def _ad_and_fd(model, params, wi, wo):
    """Forward-mode AD (jax.jvp, one unit tangent per scalar parameter), 4th-order central
    differences (truncation O(h^4): the 1e-6 budget is all AD's) and ``f(params, wi, wo)``.

    One batch of ``N_ENTRIES`` rows at ``params`` with a unit tangent each (their primal is
    ``f(params)``) and ``len(FD_OFFSETS) * N_ENTRIES`` shifted rows with a zero tangent (their
    primal is a finite-difference value), through one ``jax.vmap(jax.jvp)``. Returns
    ``(entries, ad, fd, value)``.
    """
    entries, steps = _entries(params), _steps(params)
    assert len(entries) <= N_ENTRIES
    zero = {k: np.zeros_like(v) for k, v in params.items()}
    tangents, shifted = [], []
    for (name, idx), h in zip(entries, steps):
        t = {k: v.copy() for k, v in zero.items()}
        t[name][idx] = 1.0
        tangents.append(t)
        for off in FD_OFFSETS:
            q = {k: v.copy() for k, v in params.items()}
            q[name][idx] += off * h
            shifted.append(q)
    tangents += [zero] * (N_ENTRIES - len(entries))
    shifted += [params] * (len(FD_OFFSETS) * (N_ENTRIES - len(entries)))
    f = lambda q: model.eval(q, wi, wo)  # noqa: E731
    primals = _stack([params] * N_ENTRIES + shifted)
    directions = _stack(tangents + [zero] * len(shifted))
    with jax.disable_jit():
        values, derivatives = jax.vmap(lambda q, t: jax.jvp(f, (q,), (t,)))(primals, directions)
    values = np.asarray(values)
    ad = np.asarray(derivatives)[: len(entries)]
    v = values[N_ENTRIES:].reshape(N_ENTRIES, len(FD_OFFSETS), *values.shape[1:])
    h = np.asarray(steps).reshape(-1, *([1] * (v.ndim - 2)))
    fd = (8.0 * (v[: len(entries), 0] - v[: len(entries), 1])
          - (v[: len(entries), 2] - v[: len(entries), 3])) / (12.0 * h)
    return entries, ad, fd, values[0]


def _numpy_params(params):
    return {k: np.array(v) for k, v in params.items()}


@lru_cache(maxsize=None)
def _eager_pass(index):
    """``(model, params, entries, ad, fd, value)`` of ``CONFIGS[index]`` at ``(WI, WO)``."""
    model, p = make_model_and_params(CONFIGS[index])
    p = _numpy_params(p)
    return (model, p, *_ad_and_fd(model, p, WI, WO))


@pytest.mark.parametrize("index", range(len(CONFIGS)), ids=CONFIG_IDS)
def test_reciprocity(index):
    """f(wi, wo) = f(wo, wi) to 1e-12 relative, float64 (Helmholtz reciprocity)."""
    both_ways = _eager_pass(index)[-1]
    forward, backward = both_ways[:32], both_ways[32:]
    assert np.all(forward > 0)
    np.testing.assert_allclose(backward, forward, rtol=1e-12, atol=0)


@pytest.mark.parametrize("index", range(len(CONFIGS)), ids=CONFIG_IDS)
def test_gradients_match_finite_differences(index):
    """d f / d(every parameter) by forward-mode AD = central finite differences (rel 1e-6)."""
    config = CONFIGS[index]
    model, p, entries, ad, fd, _ = _eager_pass(index)
    for (name, idx), a, d in zip(entries, ad, fd):
        scale = np.max(np.abs(a))
        assert scale > 0, f"{name}{idx}: the BRDF does not depend on it"
        np.testing.assert_allclose(a, d, rtol=1e-6, atol=1e-9 * scale, err_msg=f"{name}{idx}")
    assert {name for name, _ in entries} == set(p) == set(model.param_names) | (
        {"f90"} if config["fresnel"] == "schlick" else set()
    )


REVERSE_CONFIGS = (13, 75)


@pytest.mark.parametrize("index", REVERSE_CONFIGS, ids=[CONFIG_IDS[i] for i in REVERSE_CONFIGS])
def test_jitted_reverse_mode_matches_finite_differences(index):
    """The jitted reverse path: jax.jit(jax.grad) of a weighted sum = w . (finite differences)."""
    model, p, entries, _, fd, _ = _eager_pass(index)
    weights = np.random.default_rng(0).uniform(0.5, 1.5, size=fd.shape[1:])
    grad = jax.jit(jax.grad(lambda q: jnp.sum(weights * model.eval(q, WI, WO))))(p)
    for (name, idx), d in zip(entries, fd):
        assert float(grad[name][idx]) == pytest.approx(float(np.sum(weights * d)), rel=1e-6)


# ============================================================================ static configuration


def _primitives(model, params):
    wi, wo = random_direction_pairs(3, 8)
    return count_primitives(jax.make_jaxpr(model.eval)(params, wi, wo))


@pytest.mark.parametrize("ndf", ["ggx", "beckmann"])
def test_isotropic_program_is_smaller_and_has_no_rotation(ndf):
    iso = microfit.Model(ndf=ndf)
    aniso = microfit.Model(ndf=ndf, anisotropic=True)
    c_iso = _primitives(iso, iso.params(alpha=0.3, f0=0.9))
    c_aniso = _primitives(aniso, aniso.params(alpha_x=0.3, alpha_y=0.1, rotation=0.2, f0=0.9))
    assert sum(c_iso.values()) < sum(c_aniso.values())
    assert c_aniso.get("sin", 0) >= 1 and c_aniso.get("cos", 0) >= 1  # the test can see them
    assert c_iso.get("sin", 0) == 0 and c_iso.get("cos", 0) == 0


def test_program_without_diffuse_is_smaller():
    off, on = microfit.Model(), microfit.Model(diffuse=True)
    c_off = _primitives(off, off.params(alpha=0.3, f0=0.9))
    c_on = _primitives(on, on.params(alpha=0.3, f0=0.9, diffuse_albedo=0.2))
    assert sum(c_off.values()) < sum(c_on.values())
    # HLO of the jitted programs agrees
    wi, wo = random_direction_pairs(3, 8)
    hlo_off = jax.jit(off.eval).lower(off.params(alpha=0.3, f0=0.9), wi, wo).as_text()
    hlo_on = jax.jit(on.eval).lower(on.params(alpha=0.3, f0=0.9, diffuse_albedo=0.2), wi,
                                    wo).as_text()
    assert hlo_off.count("stablehlo.") < hlo_on.count("stablehlo.")


# ============================================================================ white furnace

FURNACE_ALPHAS = (1e-3, 0.01, 0.05, 0.2, 0.5, 1.0)
FURNACE_THETAS = (0.0, 30.0, 60.0, 75.0, 85.0, 89.0, 89.9)


@pytest.mark.parametrize("masking", microfit.masking.MASKINGS)
@pytest.mark.parametrize("ndf", ["ggx", "beckmann"])
def test_white_furnace_without_compensation_loses_energy(ndf, masking):
    """E(wo) = integral of f cos(theta_i) dw_i <= 1 for F = 1, every alpha and theta_o.

    For Smith masking E = integral of VNDF * G2/G1 <= 1 pointwise in the quadrature (whose
    VNDF sum is 1 to ~1e-7, see test_ndf), so any excess is the model's.
    """
    model = microfit.Model(ndf=ndf, masking=masking)
    wos = sph(np.radians(FURNACE_THETAS), 0.3)
    for alpha in FURNACE_ALPHAS:
        albedo = directional_albedo(model, model.params(alpha=alpha, f0=1.0), wos, alpha)[:, 0]
        assert np.all(albedo <= 1.0 + 1e-6), f"alpha={alpha}: E = {albedo}"
        assert np.all(albedo > 0.0)
        if alpha <= 1e-3:  # a near-mirror loses (almost) nothing away from grazing
            assert albedo[0] == pytest.approx(1.0, abs=1e-3)


def test_white_furnace_normal_incidence_closed_form():
    """GGX, alpha = 1, wo = normal: E = integral of c/(1+c) dc over [0, 1] = 1 - ln 2.

    With alpha = 1, D = 1/pi and G2 = G1(wi) = 2 cos(theta_i) / (1 + cos(theta_i)). The
    quadrature at n = 128 is 6.1e-5 above the closed form (measured, both maskings), so the
    bound is 7e-5: a bias of twice the quadrature error fails.
    """
    for masking in ("smith-correlated", "smith-separable"):
        model = microfit.Model(masking=masking)
        albedo = directional_albedo(model, model.params(alpha=1.0, f0=1.0),
                                    np.array([[0.0, 0.0, 1.0]]), 1.0, n=128)
        assert float(albedo[0, 0]) == pytest.approx(1.0 - math.log(2.0), abs=7e-5)


#: The figures of benchmarks/results/core_furnace.md (and BENCHMARKS.md: 0.4507 / 0.3069 /
#: 0.8573): (ndf, masking, alpha, mu_o) -> E(mu_o), single scattering, F = 1.
FURNACE_FIGURES = {
    ("ggx", "smith-correlated", 1.0, 0.5): 0.4507,
    ("ggx", "smith-correlated", 1.0, 1.0): 0.3069,
    ("ggx", "smith-correlated", 0.25, 0.5): 0.8573,
    ("ggx", "smith-correlated", 0.25, 1.0): 0.9158,
    ("ggx", "smith-separable", 1.0, 0.5): 0.4091,
    ("ggx", "smith-separable", 1.0, 1.0): 0.3069,
    ("beckmann", "smith-correlated", 1.0, 0.5): 0.7666,
    ("beckmann", "smith-correlated", 1.0, 1.0): 0.4616,
    ("beckmann", "smith-correlated", 0.25, 0.5): 0.9466,
    ("beckmann", "smith-correlated", 0.25, 1.0): 1.0000,
    ("beckmann", "smith-separable", 1.0, 0.5): 0.7563,
    ("beckmann", "smith-separable", 1.0, 1.0): 0.4616,
}


@pytest.mark.parametrize("ndf", ["ggx", "beckmann"])
def test_furnace_figures_of_the_docs(ndf):
    """The documented single-scattering albedos, to their 4 decimals: |E - figure| <= 5e-5
    (rounding) + 2e-5 (the 256-node quadrature's error: 1.5e-5 against 1 - ln 2 at GGX,
    alpha = 1, normal incidence). The table itself: ``PYTHONPATH=tests python -m benchmarks.bench_furnace``."""
    mus = np.array([0.5, 1.0])
    wos = sph(np.arccos(mus), 0.0)
    for masking in ("smith-correlated", "smith-separable"):
        model = microfit.Model(ndf=ndf, masking=masking)
        for alpha in (1.0, 0.25):
            if (ndf, masking, alpha, 1.0) not in FURNACE_FIGURES:
                continue
            albedo = directional_albedo(model, model.params(alpha=alpha, f0=1.0), wos, alpha,
                                        n=256)[:, 0]
            for mu, e in zip(mus, albedo):
                figure = FURNACE_FIGURES[(ndf, masking, alpha, mu)]
                assert abs(e - figure) <= 7e-5, (ndf, masking, alpha, mu, e, figure)
