"""The fitting package's structure: what ``import microfit`` loads, the derived entries."""

import subprocess
import sys

import numpy as np
import pytest

import microfit
from microfit.fitting.internals import derived_names, derived_source, derived_values

pytestmark = pytest.mark.precision("float64")


def _modules_after(code):
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys\n"
                          "print(' '.join(sorted(m for m in sys.modules)))"],
                         capture_output=True, text=True, check=True)
    return set(out.stdout.split())


def test_import_microfit_loads_no_optimistix_or_lineax():
    """optimistix and lineax are imported only when one of their solvers is chosen."""
    loaded = _modules_after("import microfit, microfit.fitting.lsq, microfit.fitting.batch")
    assert not {m for m in loaded if m.split(".")[0] in ("optimistix", "lineax")}
    loaded = _modules_after("from microfit.fitting._solver import optx")
    assert "optimistix" in loaded and "lineax" in loaded


@pytest.mark.parametrize("anisotropic", [False, True])
def test_derived_entries_follow_their_source(anisotropic):
    model = microfit.Model(anisotropic=anisotropic)
    for name in derived_names(model):
        source, conv = derived_source(model, name)
        assert source in model.param_names
        a = np.array([0.01, 0.25])
        expected = np.sqrt(a) if conv == "squared" else a
        np.testing.assert_allclose(derived_values(model, name, a), expected, rtol=1e-15)
    assert derived_source(model, "f0") is None
