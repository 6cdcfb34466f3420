"""Configurations as data: compare's variants run the programs of their family.

Inside :func:`microfit.fitting.shared_programs` a model without a diffuse lobe, or an
isotropic one, is fitted by the compiled programs of the anisotropic model with a diffuse
lobe (its albedo held at 0, its widths tied, its rotation held at 0;
``microfit/fitting/_family.py``). The properties: the same answer as the variant's own
programs (optimum to 1e-6 standard errors, stderr to 1e-9 relative, the same verdict and
steps), and no program compiled for the variants once the family's are.
"""

import warnings

import numpy as np
import pytest

import microfit
from fit_cases import gold_like_table
from microfit import cache
from microfit.fitting import shared_programs
from microfit.params import parse_label

pytestmark = pytest.mark.precision("float64")

FAMILY = microfit.Model(anisotropic=True, diffuse=True)
VARIANTS = [microfit.Model(), microfit.Model(diffuse=True), microfit.Model(anisotropic=True)]


def _programs():
    """Programs compiled or loaded from the run's cache so far (either is a new one)."""
    return cache.COMPILE_STATS["count"] + cache.COMPILE_STATS["loaded"]


def _fit(table, model):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", microfit.ConvergenceWarning)
        return microfit.fit(table, model)


def test_variants_through_the_family_equal_their_own_fits_and_compile_nothing():
    """Inside the block no program is compiled for a variant; outside it each variant gets its
    own, and both give the same fit."""
    table = gold_like_table(600, seed=11)
    _fit(table, FAMILY)  # the family's programs (and the table's preparation)
    before = _programs()
    with shared_programs():
        shared = [_fit(table, model) for model in VARIANTS]
    assert _programs() == before  # every variant ran the family's programs
    for model, got in zip(VARIANTS, shared):
        before = _programs()
        own = _fit(table, model)  # outside the block: the variant's own (smaller) programs
        assert _programs() > before, model
        assert got.converged == own.converged, model
        assert got.covariance_names == own.covariance_names, model
        assert got.diagnostics.steps == own.diagnostics.steps, model
        assert (got.diagnostics.identifiability["rank"]
                == own.diagnostics.identifiability["rank"]), model
        for label in own.covariance_names:
            name = parse_label(label).name
            se = np.asarray(own.stderr[name])
            # (an entry held on its bound has no finite stderr: its value to 1e-12)
            tol = np.where(np.isfinite(se), 1e-6 * se, 1e-12)
            assert np.all(np.abs(np.asarray(got.params[name]) - np.asarray(own.params[name]))
                          <= tol), (model, label)
            np.testing.assert_allclose(got.stderr[name], se, rtol=1e-9, err_msg=str(model))

