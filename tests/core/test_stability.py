"""Stress grid: no NaN or Inf in values or gradients, float32 and float64.

The grid (tests/helpers.py) has ~10^5 points per configuration: polar angles from 0 to 89.99
degrees (and the horizon and below), 8 azimuths, every ordered (wi, wo) pair, alpha = 0 exactly
and 1e-4 ... 1, anisotropy ratios up to 100 along either axis, rotations. Derivatives with
respect to every parameter are taken per point, forward (jax.jacfwd) and reverse (jax.grad of
each point's value, vmapped), so one overflowing point cannot hide in a sum.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import microfit
from helpers import config_id, stress_direction_pairs, stress_roughness

pytestmark = pytest.mark.precision("float64")

#: A covering set of configurations (running all 96 in two dtypes would take minutes): every
#: ndf x anisotropic pair meets a Smith and a Schlick-k masking, every masking appears twice,
#: every Fresnel at least twice, diffuse on and off. The ~50 other combinations reuse the
#: same component functions; tests/test_model.py runs all 96 for values and gradients.
STRESS_CONFIGS = [
    dict(ndf="ggx", anisotropic=False, masking="smith-correlated", fresnel="schlick",
         diffuse=True),
    dict(ndf="ggx", anisotropic=True, masking="smith-separable", fresnel="conductor",
         diffuse=False),
    dict(ndf="ggx", anisotropic=False, masking="schlick-ibl", fresnel="dielectric", diffuse=False),
    dict(ndf="ggx", anisotropic=True, masking="schlick-direct", fresnel="schlick", diffuse=True),
    dict(ndf="beckmann", anisotropic=False, masking="smith-separable", fresnel="conductor",
         diffuse=True),
    dict(ndf="beckmann", anisotropic=True, masking="smith-correlated", fresnel="dielectric",
         diffuse=False),
    dict(ndf="beckmann", anisotropic=False, masking="schlick-direct", fresnel="schlick",
         diffuse=False),
    dict(ndf="beckmann", anisotropic=True, masking="schlick-ibl", fresnel="conductor",
         diffuse=True),
]


#: Monochrome colours (one channel: the channels are the same code, unrolled, so one keeps
#: the compiled programs small). The dielectrics: one with total internal reflection.
STRESS_COLOURS = {
    "schlick": dict(f0=0.9, f90=0.95),
    "conductor": dict(eta=0.2, k=3.5),
    "dielectric": dict(eta=1.5),
}


def stacked_params(model, config, dtype):
    colours = dict(STRESS_COLOURS[config["fresnel"]])
    if config["fresnel"] == "dielectric" and config["anisotropic"]:
        colours["eta"] = 0.7  # TIR beyond 44 degrees
    if config["diffuse"]:
        colours["diffuse_albedo"] = 0.3
    sets = [
        model.params(dtype=dtype, **colours, **r) for r in stress_roughness(config["anisotropic"])
    ]
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *sets)


def checker(model):
    """``(outputs, run)``: values, per-point jacfwd and per-point grad over the grid, and a
    jitted reduction of them to all-finite flags and the largest value below the horizon."""

    def one(params, wi, wo):
        value = model.eval(params, wi, wo)
        jac = jax.jacfwd(lambda p: model.eval(p, wi, wo))(params)
        grad = jax.vmap(
            jax.grad(lambda p, a, b: jnp.sum(model.eval(p, a, b))), in_axes=(None, 0, 0)
        )(params, wi, wo)
        return value, jac, grad

    def outputs(stacked, wi, wo):
        return jax.vmap(one, in_axes=(0, None, None))(stacked, wi, wo)

    @jax.jit
    def run(stacked, wi, wo):
        value, jac, g_params = outputs(stacked, wi, wo)
        below = (wi[:, 2] <= 0) | (wo[:, 2] <= 0)
        finite = {"value": jnp.all(jnp.isfinite(value))}
        finite.update({f"jacfwd[{k}]": jnp.all(jnp.isfinite(v)) for k, v in jac.items()})
        finite.update({f"grad[{k}]": jnp.all(jnp.isfinite(v)) for k, v in g_params.items()})
        below_max = jnp.max(jnp.abs(jnp.where(below[None, :, None], value, 0.0)))
        return finite, below_max, jnp.sum(below)

    return outputs, run


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("config", STRESS_CONFIGS, ids=[config_id(c) for c in STRESS_CONFIGS])
def test_no_nan_or_inf_on_the_stress_grid(config, dtype):
    model = microfit.Model(**config)
    stacked = stacked_params(model, config, dtype)
    wi, wo = (jnp.asarray(w, dtype) for w in stress_direction_pairs())
    n_points = wi.shape[0] * jax.tree.leaves(stacked)[0].shape[0]
    assert n_points >= 100_000
    outputs, run = checker(model)
    shapes = jax.eval_shape(outputs, stacked, wi, wo)
    assert all(s.dtype == dtype for s in jax.tree.leaves(shapes)), "float32 must stay float32"
    finite, below_max, n_below = run(stacked, wi, wo)
    bad = sorted(k for k, ok in finite.items() if not bool(ok))
    assert not bad, f"non-finite {bad}"
    assert int(n_below) > 0 and float(below_max) == 0.0, "below the horizon must give exactly 0"


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64], ids=["float32", "float64"])
def test_alpha_zero_is_finite_and_peaked(dtype):
    """alpha = 0 is clamped to ALPHA_MIN: a finite, very peaked value, never NaN."""
    model = microfit.Model()
    p0 = model.params(alpha=0.0, f0=1.0, dtype=dtype)
    normal = jnp.asarray([[0.0, 0.0, 1.0]], dtype)
    off = jnp.asarray([[0.6, 0.0, 0.8]], dtype)
    at_peak = model.eval(p0, normal, normal)
    off_peak = model.eval(p0, off, normal)
    assert at_peak.dtype == dtype
    assert np.isfinite(at_peak).all() and float(at_peak[0, 0]) > 1e9
    assert np.isfinite(off_peak).all() and float(off_peak[0, 0]) < 1e-6
