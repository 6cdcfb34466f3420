"""Precision and executable cache of the test suite, explicit per test.

Precision: every test runs inside ``jax.enable_x64(...)`` chosen by its ``precision`` marker:
``@pytest.mark.precision("float32")`` runs it with JAX's 32-bit defaults (the float32 lane,
``tests/test_float32.py``), ``@pytest.mark.precision("float64")`` (or no marker) with 64-bit
ones. The unmarked default is float64 because that is the library's documented dtype for
fitting (../shared/DESIGN.md, "dtype"); a module states its choice with
``pytestmark = pytest.mark.precision(...)``. Module-level code (collection) runs with float64
enabled as well, so that constants built at import time have the precision of the tests that
use them.

Executable cache: the suite never touches the user's cache. ``MICROFIT_CACHE_DIR`` points at
one fresh temporary folder for the whole run (subprocesses inherit it, so a CLI process loads
what an earlier CLI process compiled). In this process microfit's persistent cache stays off
(programs are shared between tests through the in-memory cache only) and is switched off again
after every test that turned it on (an in-process CLI call does), so no test depends on the
order the tests run in. (A session-wide persistent cache was
tried and reverted in an earlier round after a segmentation fault inside XLA's compiler after
~1,150 tests; the cause was the number of executables alive in one process, not the cache:
see :func:`programs_released_after_module`.) ``@pytest.mark.cold_cache`` / :data:`COLD_CACHE` mark the tests
that must see a cold path; with the cache off in-process they need nothing more.
"""

import os
import tempfile

import jax
import pytest

SESSION_CACHE_DIR = tempfile.mkdtemp(prefix="microfit-test-cache-")
os.environ["MICROFIT_CACHE_DIR"] = SESSION_CACHE_DIR

PRECISIONS = {"float64": True, "float32": False}

#: Tests (node-id prefixes, relative to the repository) that count compilations from a cold
#: start or read the cache's default state, in files whose owners did not mark them; a test
#: file may instead carry ``pytest.mark.cold_cache`` itself.
COLD_CACHE = (
    "tests/test_compile_cache.py",  # its own folders; the default-off state
    "tests/test_posterior.py::test_one_compilation_one_call_per_half_ensemble",
    "tests/test_maps_solver.py::test_one_compile_per_configuration_and_shape",
)

jax.config.update("jax_enable_x64", True)


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "precision(name): run the test under jax.enable_x64 for 'float64' (default) or with "
        "32-bit defaults for 'float32'",
    )
    config.addinivalue_line(
        "markers",
        "cold_cache: run the test with microfit's persistent executable cache off (it counts "
        "compilations from a cold start or checks the default state)",
    )


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.nodeid.startswith(COLD_CACHE):
            item.add_marker(pytest.mark.cold_cache)


@pytest.fixture(autouse=True)
def jax_precision(request):
    """The test's precision (``"float64"`` or ``"float32"``), entered as a JAX context."""
    marker = request.node.get_closest_marker("precision")
    name = marker.args[0] if marker else "float64"
    if name not in PRECISIONS:
        raise ValueError(f"precision marker must be one of {sorted(PRECISIONS)}, got {name!r}")
    with jax.enable_x64(PRECISIONS[name]):
        yield name


@pytest.fixture(autouse=True, scope="module")
def programs_released_after_module():
    """Every executable held in memory released after each test module.

    An XLA:CPU executable holds about three memory mappings; a whole run in one process
    compiled enough of them to pass the kernel's ``vm.max_map_count`` (65,530) and crashed
    inside LLVM (a segmentation fault in ``backend_compile_and_load`` after ~1,150 tests).
    """
    yield
    import gc

    from microfit.cache import release_programs

    release_programs()
    gc.collect()


@pytest.fixture(autouse=True)
def no_persistent_cache_left_on():
    """The persistent executable cache off after each test (an in-process CLI call turns it
    on), so that no test depends on the order the tests run in."""
    yield
    from microfit.cache import disable_persistent_cache

    disable_persistent_cache()


def pytest_terminal_summary(terminalreporter):
    """This process's compilations and executables loaded from the session's cache."""
    import sys

    compile_module = sys.modules.get("microfit.cache")
    if compile_module is not None:
        stats = compile_module.COMPILE_STATS
        terminalreporter.write_line(
            f"microfit executables: {stats['count']} compiled ({stats['seconds']:.1f} s), "
            f"{stats.get('loaded', 0)} loaded from {SESSION_CACHE_DIR} "
            f"({stats.get('load_seconds', 0.0):.1f} s)")
