"""Property tests (hypothesis): random directions and parameters.

Reciprocity, non-negativity and finiteness, exactly 0 below the horizon, frame round trips.
Every example reuses one compiled program per configuration (fixed shapes).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import microfit
from microfit import frames

pytestmark = pytest.mark.precision("float64")

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True)

#: Configurations of the property tests: every NDF, masking and Fresnel, iso and aniso.
PROPERTY_MODELS = [
    microfit.Model(ndf="ggx", anisotropic=True, masking="smith-correlated", fresnel="schlick",
                   diffuse=True),
    microfit.Model(ndf="beckmann", anisotropic=True, masking="smith-separable",
                   fresnel="conductor"),
    microfit.Model(ndf="ggx", masking="schlick-direct", fresnel="dielectric"),
    microfit.Model(ndf="beckmann", masking="schlick-ibl", fresnel="schlick", diffuse=True),
]

_EVAL = {m: jax.jit(m.eval) for m in PROPERTY_MODELS}

theta_up = st.floats(0.0, math.radians(89.99))
theta_down = st.floats(math.pi / 2, math.pi)
phi = st.floats(-math.pi, math.pi)
alpha = st.floats(1e-4, 1.0)
unit_interval = st.floats(0.0, 1.0)
model_index = st.integers(0, len(PROPERTY_MODELS) - 1)


def _vec(theta, ph):
    return np.array([math.sin(theta) * math.cos(ph), math.sin(theta) * math.sin(ph),
                     math.cos(theta)])


def _params(model, ax, ay, rot, c):
    kw = {}
    if model.anisotropic:
        kw.update(alpha_x=ax, alpha_y=ay, rotation=rot)
    else:
        kw.update(alpha=ax)
    kw.update({"schlick": dict(f0=[c, 0.5 * c, 1.0 - c]),
               "conductor": dict(eta=[0.2 + c, 1.0, 2.0], k=[3.0 * c, 2.0, 0.5]),
               "dielectric": dict(eta=1.0 + 2.0 * c)}[model.fresnel])
    if model.diffuse:
        kw["diffuse_albedo"] = [c, 0.2, 0.4]
    return model.params(**kw)


@SETTINGS
@given(model_index, theta_up, phi, theta_up, phi, alpha, alpha, phi, unit_interval)
def test_reciprocity_and_non_negativity(i, ti, pi_, to, po, ax, ay, rot, c):
    model = PROPERTY_MODELS[i]
    p = _params(model, ax, ay, rot / 2, c)
    wi, wo = _vec(ti, pi_), _vec(to, po)
    f = np.asarray(_EVAL[model](p, np.stack([wi, wo]), np.stack([wo, wi])))
    assert np.all(np.isfinite(f)) and np.all(f >= 0)
    np.testing.assert_allclose(f[1], f[0], rtol=1e-12, atol=1e-300)


@SETTINGS
@given(model_index, theta_down, phi, theta_up, phi, alpha, alpha, phi, unit_interval)
def test_zero_below_the_horizon(i, tb, pb, tu, pu, ax, ay, rot, c):
    model = PROPERTY_MODELS[i]
    p = _params(model, ax, ay, rot / 2, c)
    below, up = _vec(tb, pb), _vec(tu, pu)
    below[2] = min(below[2], 0.0)  # cos(pi/2) = 6e-17 is not below the horizon
    f = np.asarray(_EVAL[model](p, np.stack([below, up]), np.stack([up, below])))
    assert np.all(f == 0.0)


_to_vec = jax.jit(frames.spherical_to_vector)
_to_sph = jax.jit(frames.vector_to_spherical)
_rus = jax.jit(frames.rusinkiewicz_from_vectors)
_unrus = jax.jit(frames.vectors_from_rusinkiewicz)
_rot = jax.jit(frames.rotate_z)


@SETTINGS
@given(st.floats(1e-6, math.pi - 1e-6), st.floats(-math.pi + 1e-9, math.pi))
def test_spherical_round_trip(theta, ph):
    w = _to_vec(theta, ph)
    t2, p2 = _to_sph(w)
    assert abs(float(t2) - theta) < 1e-12
    assert abs(math.remainder(float(p2) - ph, 2 * math.pi)) < 1e-9 / math.sin(theta)


@SETTINGS
@given(theta_up, phi, theta_up, phi)
def test_rusinkiewicz_round_trip(ti, pi_, to, po):
    wi, wo = _vec(ti, pi_), _vec(to, po)
    if np.linalg.norm(wi + wo) < 1e-6:  # the half vector is undefined
        return
    wi2, wo2 = _unrus(*_rus(wi, wo))
    np.testing.assert_allclose(wi2, wi, atol=1e-10)
    np.testing.assert_allclose(wo2, wo, atol=1e-10)


@SETTINGS
@given(theta_up, phi, phi, phi)
def test_rotation_round_trip(theta, ph, a, b):
    w = _vec(theta, ph)
    np.testing.assert_allclose(_rot(_rot(w, a), -a), w, atol=1e-14)
    np.testing.assert_allclose(_rot(_rot(w, a), b), _rot(w, a + b), atol=1e-14)
    assert abs(float(jnp.linalg.norm(_rot(w, a))) - 1.0) < 1e-14
