"""The float32 lane: recovery and stability with JAX's 32-bit defaults (x64 disabled).

Every test here runs under ``jax.enable_x64(False)`` (the ``precision("float32")`` marker of
``tests/conftest.py``), as a user who never enables x64 runs microfit, and as
``fit(dtype="float32")`` runs its solve.

- Every bundled example (``examples/data/*.csv``, each with the model it was generated
  from) converges in float32, with every parameter within 1 float64 standard error of the
  float64 fit ([trust] item 7: the gold table used to stop at "a Gauss-Newton step would
  still move f0[0] by 0.0129 standard errors").
- Noise-free recovery in float32 to :data:`F32_REL_TOL`.
- The stress grid of ``tests/core/test_stability.py`` (values, jacfwd and grad at ~10^5 points)
  stays finite and float32.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import microfit
from fit_cases import fit_quiet, noise_free_table, recovery_errors
from helpers import STRESS_CONFIGS, checker, config_id, stacked_params, stress_direction_pairs

pytestmark = pytest.mark.precision("float32")

EXAMPLES = sorted((Path(__file__).resolve().parents[2] / "examples" / "data").glob("*.csv"))

#: Noise-free recovery tolerance in float32 (relative; 16-bit-ish margin over float32's
#: 1.2e-7 resolution for the conditioning of these fits).
F32_REL_TOL = 1e-4


def _model_of(csv):
    """The model the example was generated from (its JSON sidecar's ``truth.model``)."""
    truth = json.loads(csv.with_suffix(".truth.json").read_text())["truth"]["model"]
    return microfit.Model(**{k: v for k, v in truth.items()})


def test_x64_is_off_in_this_lane():
    assert jnp.asarray(1.0).dtype == jnp.float32


@pytest.mark.parametrize("csv", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_bundled_example_converges_in_float32_within_one_float64_stderr(csv):
    assert EXAMPLES, "no bundled examples found"
    table = microfit.MeasurementTable.read_csv(csv)
    model = _model_of(csv)
    r64, _ = fit_quiet(table, model, dtype="float64")
    r32, warned = fit_quiet(table, model, dtype="float32")
    assert r64.converged, r64.diagnostics["message"]
    assert r32.converged and not warned, r32.diagnostics["message"]
    assert r32.diagnostics["dtype"] == "float32"
    for name in model.param_names:
        diff = np.abs(np.asarray(r32.params[name]) - np.asarray(r64.params[name]))
        assert np.all(diff <= np.asarray(r64.stderr[name])), (name, diff, r64.stderr[name])


def test_noise_free_recovery_in_float32():
    """GGX, isotropic, Schlick: the default model, monochrome, noise-free."""
    model = microfit.Model()
    truth = dict(alpha=0.2, f0=0.7)
    with jax.enable_x64(True):  # the truth evaluated in float64, as data_synth does
        table = noise_free_table(model, truth)
    result, warned = fit_quiet(table, model, dtype="float32", starts=1, coarse=None)
    assert result.converged and not warned, result.diagnostics["message"]
    errors = recovery_errors(result, truth)
    assert max(errors.values()) < F32_REL_TOL, errors


#: Two of the stress grid's covering configurations (``helpers.STRESS_CONFIGS``: GGX and
#: Beckmann, iso and aniso, Smith and Schlick-k masking, every Fresnel between them) re-run
#: under 32-bit defaults.
F32_STRESS = [STRESS_CONFIGS[0], STRESS_CONFIGS[7]]


@pytest.mark.parametrize("config", F32_STRESS, ids=[config_id(c) for c in F32_STRESS])
def test_stress_grid_is_finite_in_float32(config):
    model = microfit.Model(**config)
    stacked = stacked_params(model, config, jnp.float32)
    wi, wo = (jnp.asarray(w, jnp.float32) for w in stress_direction_pairs())
    outputs, run = checker(model)
    shapes = jax.eval_shape(outputs, stacked, wi, wo)
    assert all(s.dtype == jnp.float32 for s in jax.tree.leaves(shapes))
    finite, below_max, n_below = run(stacked, wi, wo)
    bad = sorted(k for k, ok in finite.items() if not bool(ok))
    assert not bad, f"non-finite {bad}"
    assert int(n_below) > 0 and float(below_max) == 0.0
