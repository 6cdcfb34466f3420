"""Ahead-of-time compilation cache for the fitting programs.

Every jitted program of :mod:`microfit.fitting` is called through :func:`call`, so that
compilations are counted (:data:`COMPILE_STATS`) and timed, and a repeated configuration with
the same argument shapes reuses its executable.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

__all__ = ["COMPILE_STATS", "call", "compiled"]

#: Ahead-of-time compiled executables, keyed by the static configuration and the shapes and
#: dtypes of the dynamic arguments.
_COMPILED = {}

#: Number of compilations and the seconds they took (tests count them; fits report them).
COMPILE_STATS = {"count": 0, "seconds": 0.0}


def compiled(jitted, static, *dynamic, cache=None, stats=None):
    """The ahead-of-time executable of ``jitted`` for ``static`` and the argument shapes.

    Cached per (function, static values, pytree structure, shapes, dtypes, x64 flag);
    compilations are counted and timed in ``stats`` (default :data:`COMPILE_STATS`).
    """
    cache = _COMPILED if cache is None else cache
    stats = COMPILE_STATS if stats is None else stats
    leaves, treedef = jax.tree_util.tree_flatten(dynamic)
    key = (
        jitted,
        tuple(sorted(static.items())),
        treedef,
        tuple((jnp.shape(x), jnp.result_type(x), jax.config.jax_enable_x64) for x in leaves),
    )
    executable = cache.get(key)
    if executable is None:
        t0 = time.perf_counter()
        executable = jitted.lower(*dynamic, **static).compile()
        stats["count"] += 1
        stats["seconds"] += time.perf_counter() - t0
        cache[key] = executable
    return executable


def call(jitted, static, *dynamic):
    """Call ``jitted`` through the compile cache, so compile time is measured."""
    return compiled(jitted, static, *dynamic)(*dynamic)
