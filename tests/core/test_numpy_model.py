"""The benchmarks' plain-numpy BRDF (benchmarks/numpy_model.py) is microfit's BRDF.

The baseline of every benchmark is an independent numpy implementation written from the
papers (Walter 2007, Heitz 2014, Schlick 1994); these tests prove it evaluates the same
function as :meth:`microfit.Model.eval` (values to 1e-10 relative in float64) and that its
hand-derived derivatives equal JAX's (``jax.jacfwd`` of microfit), so a speed ratio compares
the same computation.
"""

from __future__ import annotations

import importlib.util
import itertools
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import microfit

_PATH = pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "numpy_model.py"
_spec = importlib.util.spec_from_file_location("numpy_model", _PATH)
numpy_model = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(numpy_model)

CONFIGS = list(itertools.product(("ggx", "beckmann"), (False, True), (False, True)))
ALPHAS = (1e-3, 0.05, 0.3, 1.0)
#: Values below this (subnormal float64) count as zero: microfit underflows them to 0 where
#: the numpy form still gives ~1e-305 (Beckmann's exp(-q) at grazing half vectors).
TINY = 1e-290


def _ids(config):
    ndf, aniso, diffuse = config
    return f"{ndf}-{'aniso' if aniso else 'iso'}{'-diffuse' if diffuse else ''}"


def _directions(n, seed, zmin=1e-4):
    """``n`` pairs uniform over the hemisphere ``z >= zmin`` (grazing included)."""
    rng = np.random.default_rng(seed)

    def hemi():
        z = zmin + (1.0 - zmin) * rng.random(n)
        phi = 2.0 * math.pi * rng.random(n)
        r = np.sqrt(1.0 - z * z)
        return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)

    return hemi(), hemi()


def _params(model, alpha):
    kw = dict(f0=[0.9, 0.5, 0.04])
    if model.anisotropic:
        kw.update(alpha_x=alpha, alpha_y=0.3 * alpha, rotation=0.7)
    else:
        kw.update(alpha=alpha)
    if model.diffuse:
        kw.update(diffuse_albedo=[0.2, 0.5, 0.1])
    return model.params(**kw)


def _numpy_params(params):
    return {k: np.asarray(v, np.float64) for k, v in params.items()}


@pytest.mark.parametrize("config", CONFIGS, ids=_ids)
def test_values_match_microfit(config):
    ndf, aniso, diffuse = config
    model = microfit.Model(ndf=ndf, anisotropic=aniso, diffuse=diffuse)
    brdf = numpy_model.NumpyBRDF(ndf, aniso, diffuse)
    wi, wo = _directions(20_000, seed=1)
    # A few exact special cases: normal incidence and the mirror direction.
    wi[:2] = [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]]
    wo[:2] = [[0.0, 0.0, 1.0], [-0.6, 0.0, 0.8]]
    for alpha in ALPHAS:
        params = _params(model, alpha)
        ref = np.asarray(model.eval(params, wi, wo))
        got = brdf.eval(_numpy_params(params), wi, wo)
        assert got.shape == ref.shape == (wi.shape[0], 3)
        assert np.all(np.isfinite(got))
        err = np.abs(got - ref)
        assert np.all(err <= 1e-10 * np.abs(ref) + TINY), (alpha, np.max(err / (np.abs(ref) + TINY)))


@pytest.mark.parametrize("config", CONFIGS, ids=_ids)
def test_derivatives_match_jax(config):
    ndf, aniso, diffuse = config
    model = microfit.Model(ndf=ndf, anisotropic=aniso, diffuse=diffuse)
    brdf = numpy_model.NumpyBRDF(ndf, aniso, diffuse)
    wi, wo = _directions(2_000, seed=2, zmin=0.01)
    geom = brdf.geometry(wi, wo)
    names = brdf.roughness_names + ("f0",) + (("diffuse_albedo",) if diffuse else ())
    colour = {"f0", "diffuse_albedo"}

    def unvec(v):
        out, i = {}, 0
        for name in names:
            size = 3 if name in colour else 1
            out[name] = v[i : i + size] if name in colour else v[i]
            i += size
        return out

    def value_twice(v):
        value = model.traced_eval(unvec(v), wi, wo)
        return value, value

    # One compile: the Jacobian and, as its auxiliary output, microfit's value.
    jacobian = jax.jit(jax.jacfwd(value_twice, has_aux=True))
    for alpha in (0.01, 0.3, 0.8):
        params = _params(model, alpha)
        vec = jnp.concatenate([jnp.atleast_1d(params[n]) for n in names])
        jac, value = (np.asarray(a) for a in jacobian(vec))  # (N, C, P), (N, C)
        for c, (f, jac_c) in enumerate(brdf.jacobian_channels(_numpy_params(params), geom)):
            ref = jac[:, c, :]
            scale = np.max(np.abs(ref), axis=0)
            assert np.all(np.abs(jac_c - ref) <= 1e-8 * np.abs(ref) + 1e-10 * scale + TINY), (
                alpha, c)
            np.testing.assert_allclose(f, value[:, c], rtol=1e-10, atol=TINY)


def test_below_horizon_is_zero():
    brdf = numpy_model.NumpyBRDF("ggx", True, True)
    wi = np.array([[0.0, 0.6, -0.8], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    wo = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, -0.8], [0.0, 0.0, 1.0]])
    params = dict(alpha_x=0.2, alpha_y=0.1, rotation=0.3, f0=np.array([0.5]),
                  diffuse_albedo=np.array([0.5]))
    assert np.array_equal(brdf.eval(params, wi, wo), np.zeros((3, 1)))


def test_log_residual_jacobian_matches_finite_differences():
    brdf = numpy_model.NumpyBRDF("ggx", True, True)
    wi, wo = _directions(500, seed=3, zmin=0.05)
    truth = dict(alpha_x=0.2, alpha_y=0.08, rotation=0.4, f0=np.array([0.9, 0.6, 0.5]),
                 diffuse_albedo=np.array([0.1, 0.2, 0.3]))
    y = brdf.eval(truth, wi, wo) * np.exp(0.01 * np.random.default_rng(4).standard_normal((500, 3)))
    problem = numpy_model.LogResidualProblem(brdf, wi, wo, y)
    x = problem.to_x(dict(truth, alpha_x=0.25, f0=np.array([0.8, 0.5, 0.4])))
    jac = problem.jacobian(x)
    h = 1e-6
    fd = np.stack([(problem.residual(x + h * e) - problem.residual(x - h * e)) / (2 * h)
                   for e in np.eye(x.size)], axis=-1)
    np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-7 * np.max(np.abs(fd)))
    np.testing.assert_allclose(problem.to_x(problem.params(x)), x, rtol=1e-15)


def test_float32_stays_float32():
    brdf = numpy_model.NumpyBRDF("ggx", True)
    wi, wo = _directions(1000, seed=5, zmin=0.05)
    params = dict(alpha_x=0.2, alpha_y=0.1, rotation=0.3, f0=np.array([0.9, 0.6, 0.5]))
    f32 = brdf.eval(params, wi, wo, dtype=np.float32)
    f64 = brdf.eval(params, wi, wo)
    assert f32.dtype == np.float32
    np.testing.assert_allclose(f32, f64, rtol=1e-4, atol=1e-30)
