"""Compiled programs by configuration: the in-memory table, the one counter, the disk lookup.

Every jitted program of microfit is called through :func:`call` (or fetched with
:func:`compiled`), so that compilations are counted (:data:`COMPILE_STATS`, the one counter)
and a repeated configuration with the same argument shapes reuses its executable. With
:func:`enable_persistent_cache` each new executable is also stored in the cache folder
(:mod:`microfit.cache.store`), so a later process loads it (milliseconds) instead of tracing,
lowering and compiling it again (seconds: JAX's own persistent cache only skips XLA's step).

An entry's key is the function's qualified name, the static configuration (a stable
``repr``), the argument tree, shapes and dtypes, the x64 flag, jax/jaxlib versions, a digest
of microfit's own sources, the backend and the CPU (model and instruction-set flags). Any
failure to describe, authenticate or rebuild an executable falls back to compiling it.
"""

from __future__ import annotations

import collections
import hashlib
import os
import platform
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import _jax_compat
from .store import ENTRY_FORMAT, open_store, warn_once

__all__ = ["COMPILE_STATS", "MAX_PROGRAMS", "ProgramTable", "call", "compiled",
           "compile_notice", "disable_persistent_cache", "enable_persistent_cache",
           "persistent_cache_dir", "release_programs"]

#: The most executables one table keeps in memory. Each XLA:CPU executable holds about three
#: memory mappings of its code; a process that compiles without bound (a resident server, a
#: long test run) reaches the kernel's ``vm.max_map_count`` (65,530 by default, ~20,000
#: executables) and LLVM then crashes inside the next compilation. The least recently used
#: executable is dropped past this bound (a later call compiles or loads it again).
MAX_PROGRAMS = 2048


class ProgramTable(collections.OrderedDict):
    """Executables by key, least recently used first, at most ``limit`` of them."""

    def __init__(self, limit=MAX_PROGRAMS):
        super().__init__()
        self.limit = limit

    def get(self, key, default=None):
        value = super().get(key, default)
        if value is not default:
            self.move_to_end(key)
        return value

    def __setitem__(self, key, value):
        super().__setitem__(key, value)
        self.move_to_end(key)
        while len(self) > self.limit:
            self.popitem(last=False)


#: Ahead-of-time compiled executables, keyed by the static configuration and the shapes and
#: dtypes of the dynamic arguments.
_COMPILED = ProgramTable()

#: Every table :func:`compiled` has filled (the posterior keeps its own), for
#: :func:`release_programs`.
_TABLES = [_COMPILED]

#: Compilations (``count``, ``seconds``) and executables loaded from the persistent cache
#: (``loaded``, ``load_seconds``); tests count them, fits report them.
COMPILE_STATS = {"count": 0, "seconds": 0.0, "loaded": 0, "load_seconds": 0.0}

#: Guards the tables and counters, and gives each key one compile when threads ask for the
#: same program (``microfit compare`` fits its families in threads).
_LOCK = threading.Lock()
_KEY_LOCKS = {}

#: The persistent store in use (None: in memory only).
_STORE = {"store": None}


def default_cache_dir():
    """``$MICROFIT_CACHE_DIR``, else ``$XDG_CACHE_HOME/microfit`` (``~/.cache/microfit``)."""
    return Path(os.environ.get("MICROFIT_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "microfit"))


def enable_persistent_cache(path=None):
    """Keep compiled executables on disk, so a later process does not trace them again.

    Parameters
    ----------
    path : str or Path, optional
        The cache folder; default :func:`default_cache_dir`. Executables go to its
        ``executables`` subfolder.

    Returns
    -------
    Path or None
        The executables folder, or None when it cannot be created or is not trusted
        (:mod:`microfit.cache.store`; one line on stderr says why). The cache then stays in
        memory; nothing fails.
    """
    why = _jax_compat.unsupported()
    if why is not None:
        warn_once(f"{why}; compiling in memory")
        _STORE["store"] = None
        return None
    store = open_store(default_cache_dir() if path is None else path)
    _STORE["store"] = store
    return None if store is None else store.folder


def disable_persistent_cache():
    """Back to the in-memory cache only (the default)."""
    _STORE["store"] = None


def release_programs():
    """Forget every executable held in memory (microfit's tables and JAX's own caches).

    Nothing is lost but time: a later call loads the program from the persistent cache or
    compiles it again. Long-lived processes (the test suite between modules) call it so that
    their memory mappings stay bounded (:data:`MAX_PROGRAMS`).
    """
    for table in _TABLES:
        table.clear()
    jax.clear_caches()


def persistent_cache_dir():
    """The executables folder in use, or None when the cache is in memory only."""
    store = _STORE["store"]
    return None if store is None else store.folder


#: The function told, before each compilation, which program is compiled (``None``: silent);
#: set by :func:`compile_notice`.
_NOTICE = {"hook": None}


class compile_notice:  # noqa: N801 -- used as a context manager, named like one
    """Within the block, call ``hook(name)`` before each compilation (not a load).

    ``name`` is the jitted function's name. The CLI uses it to say what a long first run is
    doing ("compiling ...: first run only, cached"); ``hook=None`` silences it (``-q``).
    """

    def __init__(self, hook):
        self.hook = hook

    def __enter__(self):
        self.previous, _NOTICE["hook"] = _NOTICE["hook"], self.hook
        return self

    def __exit__(self, *exc):
        _NOTICE["hook"] = self.previous
        return False


def compiled(jitted, static, *dynamic, cache=None, stats=None):
    """The ahead-of-time executable of ``jitted`` for ``static`` and the argument shapes.

    Cached per (function, static values, pytree structure, shapes, dtypes, x64 flag) in
    memory, and on disk once :func:`enable_persistent_cache` was called. Compilations are
    counted and timed in ``stats`` (default :data:`COMPILE_STATS`) under ``count`` and
    ``seconds``; executables loaded from disk under ``loaded`` and ``load_seconds``.

    Parameters
    ----------
    jitted : jax.jit-wrapped function
        Its static arguments are keyword-only (``static_argnames``).
    static : dict
        The static keyword arguments (hashable; their ``repr`` must be stable).
    *dynamic
        Example arguments (arrays or pytrees of arrays), the executable's signature.
    cache, stats : dict, optional
        Another in-memory cache and counter (the posterior keeps its own).
    """
    cache = _COMPILED if cache is None else cache
    if cache is not _COMPILED and all(cache is not table for table in _TABLES):
        _TABLES.append(cache)
    stats = COMPILE_STATS if stats is None else stats
    leaves, treedef = jax.tree_util.tree_flatten(dynamic)
    x64 = bool(jax.config.jax_enable_x64)
    key = (
        jitted,
        tuple(sorted(static.items())),
        treedef,
        tuple((_aval_key(x), x64) for x in leaves),
    )
    with _LOCK:
        executable = cache.get(key)
        if executable is not None:
            return executable
        key_lock = _KEY_LOCKS.setdefault(key, threading.Lock())
    with key_lock:  # another thread compiling this key: wait for it, then use its program
        with _LOCK:
            executable = cache.get(key)
        if executable is None:
            executable = _persistent(jitted, static, dynamic, leaves, treedef, stats)
            with _LOCK:
                cache[key] = executable
    with _LOCK:
        _KEY_LOCKS.pop(key, None)
    return executable


def _aval_key(x):
    """Shape, dtype and weak type of an argument: attribute reads for arrays (``jnp.shape``
    plus ``jnp.result_type`` cost ~15 us a leaf, a fit's calls have ~100 leaves)."""
    if isinstance(x, (jax.Array, np.ndarray)):
        return x.shape, x.dtype, bool(getattr(x, "weak_type", False))
    return jnp.shape(x), jnp.result_type(x), None


def call(jitted, static, *dynamic):
    """Call ``jitted`` through the compile cache, so compile time is measured."""
    return compiled(jitted, static, *dynamic)(*dynamic)


def _persistent(jitted, static, dynamic, leaves, treedef, stats):
    """Load the executable from the store, or compile it (and store it there)."""
    store = _STORE["store"]
    entry_key = None
    if store is not None:
        avals = [jax.typeof(x) for x in leaves]
        entry_key = _entry_key(jitted, static, treedef, avals)
        if entry_key is not None:
            t0 = time.perf_counter()
            executable = _load(store, entry_key, dynamic, avals)
            if executable is not None:
                with _LOCK:
                    stats["loaded"] = stats.get("loaded", 0) + 1
                    stats["load_seconds"] = (stats.get("load_seconds", 0.0)
                                             + time.perf_counter() - t0)
                return executable
    hook = _NOTICE["hook"]
    if hook is not None:
        hook(getattr(jitted, "__name__", "a program"))
    t0 = time.perf_counter()
    executable = jitted.lower(*dynamic, **static).compile()
    with _LOCK:
        stats["count"] += 1
        stats["seconds"] += time.perf_counter() - t0
    if entry_key is not None:
        description = _jax_compat.describe(executable)
        if description is not None:
            payload, header = description
            store.save(entry_key, header, payload)
    return executable


def _load(store, entry_key, dynamic, avals):
    """The stored executable of ``entry_key`` rebuilt for ``dynamic``, or None."""
    entry = store.load(entry_key)
    if entry is None:
        return None
    try:
        return _jax_compat.rebuild(entry.header, entry.payload, dynamic, avals)
    except Exception:  # noqa: BLE001 -- any failure to rebuild means: compile it again
        return None


def _entry_key(jitted, static, treedef, avals):
    """The JSON-able key of an entry, or None when the configuration has no stable repr."""
    statics = {}
    for name, value in sorted(static.items()):
        text = repr(value)
        if " at 0x" in text:  # an object's default repr names its address: not stable
            return None
        statics[name] = text
    return {
        "format": ENTRY_FORMAT,
        "function": f"{getattr(jitted, '__module__', '?')}.{getattr(jitted, '__qualname__', '?')}",
        "static": statics,
        "args": {"tree": str(treedef), "avals": [_jax_compat.aval_spec(a) for a in avals]},
        "x64": bool(jax.config.jax_enable_x64),
        "environment": environment(),
    }


#: What every entry key records of the process (filled once by :func:`environment`; a test
#: may pin fields, e.g. ``microfit_sources``, so that edits elsewhere do not change keys).
ENVIRONMENT = {}


def environment():
    """What an executable depends on besides its arguments (computed once per process)."""
    if not ENVIRONMENT:
        import jaxlib

        device = jax.devices()[0]
        backend = device.client
        ENVIRONMENT.update(
            jax=jax.__version__,
            jaxlib=jaxlib.__version__,
            python=platform.python_version(),
            platform=backend.platform,
            platform_version=backend.platform_version,
            device=device.device_kind,
            devices=len(jax.devices()),
            machine=platform.machine(),
            cpu=_cpu_identity(),
            xla_flags=os.environ.get("XLA_FLAGS", ""),
            matmul_precision=str(jax.config.jax_default_matmul_precision),
            microfit_sources=_source_digest(),
        )
    return ENVIRONMENT


def _cpu_identity():
    """The CPU model and its instruction-set flags (XLA:CPU compiles for the host's)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    fields = {}
    for line in text.splitlines():
        name, sep, value = line.partition(":")
        name = name.strip()
        if sep and name in ("model name", "flags", "Features", "CPU part") and name not in fields:
            fields[name] = value.strip()
    flags = fields.pop("flags", fields.pop("Features", ""))
    return {**fields, "flags_sha256": hashlib.sha256(flags.encode()).hexdigest()}


def _source_digest():
    """SHA-256 of microfit's own Python sources: an edited program is a different program."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()
