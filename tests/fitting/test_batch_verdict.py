"""``fit_batch`` judges each table as ``fit`` does, lack of fit included (one verdict)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import microfit
from fit_cases import synth

pytestmark = pytest.mark.precision("float64")


def _misfit(seed):
    """A gold table times a smooth factor of the view elevation: far outside its 1 % noise."""
    table, _ = synth("gold", samples=256, noise="lognormal:sigma=0.01", seed=seed)
    values = table.values * (1.0 + 0.5 * table.wo[:, 2:3] ** 2)
    return microfit.MeasurementTable.from_arrays(table.wi, table.wo, values)


def test_the_batch_runs_fits_lack_of_fit_test():
    """A misfit table and a clean one: the general batch engine reports the same lack-of-fit
    test as ``microfit.fit`` (ratio to 1e-3, same flag and verdict), and flags the misfit."""
    tables = [_misfit(1), synth("gold", samples=256, noise="lognormal:sigma=0.01", seed=2)[0]]
    model = microfit.Model()
    batch = microfit.fit_batch(tables, model, engine="general").results()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        single = [microfit.fit(t, model) for t in tables]
    for b, s in zip(batch, single):
        lb, ls = b.diagnostics["lack_of_fit"], s.diagnostics["lack_of_fit"]
        assert lb["flag"] == ls["flag"] and lb["n_pairs"] == ls["n_pairs"]
        assert lb["ratio"] == pytest.approx(ls["ratio"], rel=1e-3)
        assert b.converged == s.converged
    assert batch[0].diagnostics["lack_of_fit"]["flag"] != "none"
    assert any("lack of fit" in w for w in batch[0].diagnostics["warnings"])
    assert batch[1].diagnostics["lack_of_fit"]["flag"] == "none" and batch[1].converged
