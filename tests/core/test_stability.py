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
from helpers import STRESS_CONFIGS, checker, config_id, stacked_params, stress_direction_pairs

pytestmark = pytest.mark.precision("float64")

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
