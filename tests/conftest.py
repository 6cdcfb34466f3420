"""Precision and executable cache of the test suite, explicit per test.

Precision: every test runs inside ``jax.enable_x64(...)`` chosen by its ``precision`` marker:
``@pytest.mark.precision("float32")`` runs it with JAX's 32-bit defaults (the float32 lane,
``tests/fitting/test_float32.py``), ``@pytest.mark.precision("float64")`` (or no marker) with 64-bit
ones. The unmarked default is float64 because that is the library's documented dtype for
fitting (../shared/DESIGN.md, "dtype"); a module states its choice with
``pytestmark = pytest.mark.precision(...)``. Module-level code (collection) runs with float64
enabled as well, so that constants built at import time have the precision of the tests that
use them.

Executable cache: the suite never touches the user's cache. ``MICROFIT_CACHE_DIR`` points at
one fresh temporary folder for the whole run, shared by the xdist workers (the controller
makes it, the workers inherit it) and by every CLI subprocess, and every test runs with
microfit's persistent cache on in that folder: a program compiled once in the run is loaded
(milliseconds) by any later test, file, worker or process instead of compiled again (seconds).
The tests that must see a cold path are marked ``@pytest.mark.cold_cache`` (or listed in
:data:`COLD_CACHE`); they run with the persistent cache off. Between tests the cache is on in
that folder too (:func:`executable_cache_for_fixtures`): pytest sets up a module's or the
session's fixtures before any test's own, and a fixture's fit must load and store programs as
a test does (with the cache off there, module fixtures compiled programs other files had
compiled, and stored none). Executables held in memory are released after each module
(:func:`programs_released_after_module`).
"""

import os
import tempfile

import jax
import pytest

#: The run's executable cache (made by the first process, the xdist controller; inherited).
SESSION_CACHE_DIR = (os.environ.get("MICROFIT_TEST_SESSION_CACHE")
                     or tempfile.mkdtemp(prefix="microfit-test-cache-"))
os.environ["MICROFIT_TEST_SESSION_CACHE"] = SESSION_CACHE_DIR
os.environ["MICROFIT_CACHE_DIR"] = SESSION_CACHE_DIR

PRECISIONS = {"float64": True, "float32": False}

#: Tests (node-id prefixes, relative to the repository) that count compilations from a cold
#: start or read the cache's default state, in files whose owners did not mark them; a test
#: file may instead carry ``pytest.mark.cold_cache`` itself.
COLD_CACHE = (
    "tests/house/test_compile_cache.py",  # its own folders; the default-off state
    "tests/fitting/test_posterior.py::test_one_compilation_one_call_per_half_ensemble",
    "tests/maps/test_maps_solver.py::test_one_compile_per_configuration_and_shape",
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


@pytest.fixture(autouse=True, scope="session")
def executable_cache_for_fixtures():
    """The run's persistent executable cache on from the session's start (set up before any
    module's fixtures), off at its end."""
    from microfit.cache import disable_persistent_cache, enable_persistent_cache

    enable_persistent_cache(SESSION_CACHE_DIR)
    yield
    disable_persistent_cache()


@pytest.fixture(autouse=True)
def session_executable_cache(request):
    """The run's persistent executable cache on during the test (off for ``cold_cache``
    tests), and on in the run's folder again after it (an in-process CLI call may have
    pointed it elsewhere, a test may have switched it off), for the next fixtures."""
    from microfit.cache import disable_persistent_cache, enable_persistent_cache

    if request.node.get_closest_marker("cold_cache") is None:
        enable_persistent_cache(SESSION_CACHE_DIR)
    else:
        disable_persistent_cache()
    yield
    enable_persistent_cache(SESSION_CACHE_DIR)


def pytest_sessionfinish(session):
    """Each test process (an xdist worker, or the one process) leaves its counts of
    compilations and loads in the run's cache folder, for :func:`pytest_terminal_summary`."""
    import json
    import sys

    module = sys.modules.get("microfit.cache")
    if module is None:
        return
    folder = os.path.join(SESSION_CACHE_DIR, "test-stats")
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, f"{os.getpid()}.json"), "w") as f:
        json.dump(module.COMPILE_STATS, f)


def pytest_terminal_summary(terminalreporter):
    """The run's compilations and executables loaded from its cache, over every process."""
    import json

    folder = os.path.join(SESSION_CACHE_DIR, "test-stats")
    total = {"count": 0, "seconds": 0.0, "loaded": 0, "load_seconds": 0.0}
    names = sorted(os.listdir(folder)) if os.path.isdir(folder) else []
    for name in names:
        with open(os.path.join(folder, name)) as f:
            stats = json.load(f)
        for key in total:
            total[key] += stats.get(key, 0)
    terminalreporter.write_line(
        f"microfit executables ({len(names)} test processes): {total['count']} compiled "
        f"({total['seconds']:.1f} s), {total['loaded']} loaded from {SESSION_CACHE_DIR} "
        f"({total['load_seconds']:.1f} s)")
