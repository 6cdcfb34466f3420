"""Precision of the test suite, explicit per test.

Every test runs inside ``jax.enable_x64(...)`` chosen by its ``precision`` marker:
``@pytest.mark.precision("float32")`` runs it with JAX's 32-bit defaults (the float32 lane,
``tests/test_float32.py``), ``@pytest.mark.precision("float64")`` (or no marker) with 64-bit
ones. The unmarked default is float64 because that is the library's documented dtype for
fitting (../shared/DESIGN.md, "dtype"); a module states its choice with
``pytestmark = pytest.mark.precision(...)``.

Module-level code (collection) runs with float64 enabled as well, so that constants built at
import time have the precision of the tests that use them.

The suite never touches the user's cache: ``MICROFIT_CACHE_DIR`` points at a fresh temporary
folder for the whole run (subprocesses inherit it), and microfit's persistent executable cache,
which an in-process CLI call switches on, is switched off again after every test.
"""

import os
import tempfile

import jax
import pytest

os.environ["MICROFIT_CACHE_DIR"] = tempfile.mkdtemp(prefix="microfit-test-cache-")

PRECISIONS = {"float64": True, "float32": False}

jax.config.update("jax_enable_x64", True)


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "precision(name): run the test under jax.enable_x64 for 'float64' (default) or with "
        "32-bit defaults for 'float32'",
    )


@pytest.fixture(autouse=True)
def jax_precision(request):
    """The test's precision (``"float64"`` or ``"float32"``), entered as a JAX context."""
    marker = request.node.get_closest_marker("precision")
    name = marker.args[0] if marker else "float64"
    if name not in PRECISIONS:
        raise ValueError(f"precision marker must be one of {sorted(PRECISIONS)}, got {name!r}")
    with jax.enable_x64(PRECISIONS[name]):
        yield name


@pytest.fixture(autouse=True)
def no_persistent_cache_left_on():
    """Switch microfit's persistent executable cache off after each test (an in-process CLI
    call switches it on), so that no test depends on the order the tests run in."""
    yield
    from microfit.fitting import disable_persistent_cache

    disable_persistent_cache()
