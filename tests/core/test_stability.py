"""Stress grid: no NaN or Inf in values or gradients, float32 and float64.

The grid (tests/helpers.py) has ~10^5 points per configuration: polar angles from 0 to 89.99
degrees (and the horizon and below), 8 azimuths, every ordered (wi, wo) pair, alpha = 0 exactly
and 1e-4 ... 1, anisotropy ratios up to 100 along either axis, rotations. Derivatives with
respect to every parameter are taken per point, forward (jax.jacfwd) and reverse (jax.grad of
each point's value, vmapped), so one overflowing point cannot hide in a sum.
"""

from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import microfit
from helpers import STRESS_CONFIGS, checker, config_id, stacked_params, stress_direction_pairs

pytestmark = pytest.mark.precision("float64")


def _grid_inputs(index, dtype):
    model = microfit.Model(**STRESS_CONFIGS[index])
    stacked = stacked_params(model, STRESS_CONFIGS[index], dtype)
    wi, wo = (jnp.asarray(w, dtype) for w in stress_direction_pairs())
    return model, stacked, wi, wo


@lru_cache(maxsize=None)
def _grid_checks(dtype):
    """``[(finite, below_max, n_below)]`` of every configuration, by ONE compiled program per
    dtype holding every configuration's checker (one program per configuration compiles
    about 2x slower in all: measured, the per-program cost of XLA:CPU)."""
    runs, args = [], []
    for index in range(len(STRESS_CONFIGS)):
        model, stacked, wi, wo = _grid_inputs(index, dtype)
        runs.append(checker(model)[1])
        args.append(stacked)

    @jax.jit
    def every_config(stacked_sets, wi, wo):
        return [run(stacked, wi, wo) for run, stacked in zip(runs, stacked_sets)]

    return jax.device_get(every_config(args, wi, wo))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("index", range(len(STRESS_CONFIGS)),
                         ids=[config_id(c) for c in STRESS_CONFIGS])
def test_no_nan_or_inf_on_the_stress_grid(index, dtype):
    model, stacked, wi, wo = _grid_inputs(index, dtype)
    n_points = wi.shape[0] * jax.tree.leaves(stacked)[0].shape[0]
    assert n_points >= 100_000
    outputs, _ = checker(model)
    shapes = jax.eval_shape(outputs, stacked, wi, wo)
    assert all(s.dtype == dtype for s in jax.tree.leaves(shapes)), "float32 must stay float32"
    finite, below_max, n_below = _grid_checks(jnp.dtype(dtype))[index]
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
