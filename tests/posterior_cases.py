"""Shared cases of the posterior tests (test_posterior.py, test_logprob.py, test_ensemble.py).

The tables come from data_synth with known truth (copper: alpha 0.1225, F0 away from the
bounds), on a fixed goniometer grid so every table has the same shape and the compiled
functions are reused.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import microfit
from data_synth.generate import synthesize
from microfit import MeasurementTable, Model
from microfit.fitting import ConvergenceWarning, sample_posterior

MODEL = Model()
SAMPLES = 400


def synthetic(material="copper", seed=0, noise="lognormal:sigma=0.03", sigma=True,
              samples=SAMPLES):
    """A synthetic goniometer table and its truth (the same directions for every seed)."""
    tb = synthesize(material, geometry="goniometer", samples=samples, noise=noise, seed=seed)
    table = MeasurementTable.from_arrays(tb.wi, tb.wo, tb.values,
                                         sigma=tb.sigma if sigma else None)
    return table, {k: np.asarray(v) for k, v in tb.truth.params.items()}


def quiet_sample(*args, **kwargs):
    """sample_posterior with its (expected, short-chain) convergence warnings silenced."""
    kwargs.setdefault("progress", False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return sample_posterior(*args, **kwargs)


@pytest.fixture(scope="module")
def copper():
    """A copper table (seed 11), its truth and its least-squares fit."""
    table, truth = synthetic(seed=11)
    result = microfit.fit(table, MODEL, coarse=None)
    return table, truth, result
