"""``run_lanes``: the per-texel solver (:mod:`microfit.solve.lanes`) run on a batch.

On the CPU the batch is split over one host thread per core (one XLA:CPU execution of the
solver keeps about one core busy with lanes this small), padded to whole chunks of
:data:`~microfit.solve.lanes.LANE_CHUNK` lanes so that one program serves every slice, and
compiled once by the caller's ``compiled`` (microfit's executable cache: counted, kept on
disk when the persistent cache is on; the core does not import the cache). Over several
devices the lanes are sharded (``shard_map``).
Inputs are prepared in numpy: no eager JAX operation, each of which would compile on first
use.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache, partial

import jax
import numpy as np

from .constants import floor_eps
from .lackfit import FAIL_CODE
from .lackfit_batch import lack_of_fit_batch, untested
from .lane_records import SolverConfig
from .verdict import floor_weights
from .lanes import LANE_CHUNK, fit_lanes, fit_lanes_impl

__all__ = ["run_lanes", "cpu_workers"]


@lru_cache(maxsize=None)
def _fit_sharded(config, shared_geometry, sharding):
    """The solver under ``shard_map``: each device runs the program of its own lanes."""
    from jax.sharding import PartitionSpec as P

    geo = P() if shared_geometry else P("texels")
    fn = partial(fit_lanes_impl, config=config, shared_geometry=shared_geometry)
    return jax.jit(jax.shard_map(fn, mesh=sharding.lanes.mesh,
                                 in_specs=(P("texels"), P("texels"), geo, geo),
                                 out_specs=P("texels"), check_vma=False))


def _judged(out, y, weight, wi, wo, lack_of_fit=None):
    """The :class:`TexelFit` of the solver's ``out`` (its fit and the residuals ``(T, C,
    M)``) with the lack-of-fit test of every texel (on the host, numpy: the rules of
    :func:`~.lackfit.lack_of_fit`); a texel that fails it is not converged. ``y``,
    ``weight``: (T, C, M) as the solver got them; ``lack_of_fit``: as :func:`run_lanes`'."""
    fit, r = jax.device_get(out)
    if lack_of_fit is False or (lack_of_fit is None and np.ndim(wi) == 3):
        solved = np.asarray(fit.converged, bool)
        return fit._replace(solver_converged=solved, lack_of_fit=untested(len(solved)))
    y, weight = np.asarray(y, np.float64), np.asarray(weight)
    kept = weight > 0
    eps = floor_eps(np.max(np.where(kept, y, 0.0), axis=2))[:, :, None]
    w = np.where(kept, floor_weights(y, eps), 0.0)  # (0: a dropped sample)
    lack = lack_of_fit_batch(np.swapaxes(r, 1, 2), np.swapaxes(w, 1, 2), wi, wo,
                             np.swapaxes(y, 1, 2))
    solved = np.asarray(fit.converged, bool)
    return fit._replace(converged=solved & (lack.flag != FAIL_CODE), solver_converged=solved,
                        lack_of_fit=lack)


def cpu_workers():
    """Host threads :func:`fit_texels` splits a CPU batch over: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


@lru_cache(maxsize=1)
def _pool(n):
    return ThreadPoolExecutor(max_workers=n, thread_name_prefix="microfit-texels")


def _run_parts(y, weight, wi, wo, *, config, shared, parts, compiled, lack_of_fit):
    """Run :func:`fit_lanes` on ``parts`` equal slices of the lanes, one host thread each.

    One XLA:CPU execution keeps about one core busy with lanes this small; slices on
    concurrent threads use them all. The lanes are padded (with copies of the first) to
    ``parts`` slices of a whole number of chunks: one program, no remainder program. The
    inputs are numpy arrays (no eager JAX operation: each would compile on first use).
    """
    t = y.shape[0]
    size = -(-t // parts)
    chunk = min(LANE_CHUNK, size)
    size = -(-size // chunk) * chunk
    pad = size * parts - t

    def padded(a):
        return np.concatenate([a, np.repeat(a[:1], pad, axis=0)]) if pad else a

    y, weight = padded(y), padded(weight)
    if not shared:
        wi, wo = padded(wi), padded(wo)

    def args(k):
        sl = slice(k * size, (k + 1) * size)
        return (y[sl], weight[sl]) + ((wi, wo) if shared else (wi[sl], wo[sl]))

    # Compiled here, once; the threads only run it.
    static = dict(config=config, shared_geometry=shared)
    if compiled is None:
        exe = fit_lanes.lower(*args(0), **static).compile()
    else:
        exe = compiled(fit_lanes, static, *args(0))
    if parts == 1:
        a = args(0)
        out = jax.tree_util.tree_map(lambda x: x[:t], exe(*a))
        return _judged(out, a[0][:t], a[1][:t], *((wi, wo) if shared else (wi[:t], wo[:t])),
                       lack_of_fit)
    x64 = config.dtype == "float64"

    def run(k):  # enable_x64 is per thread
        with jax.enable_x64(x64):
            a = args(k)
            return _judged(exe(*a), *a, lack_of_fit)

    outs = list(_pool(parts).map(run, range(parts)))
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a)[:t], *outs)


def run_lanes(y, wi, wo, weight=None, *, config=SolverConfig(), sharding=None, workers=None,
              compiled=None, lack_of_fit=None):
    """Fit ``config.model`` to every texel's samples at once.

    Parameters
    ----------
    y : array_like, shape (T, M, C)
        BRDF samples (1/sr) of ``T`` texels, ``M`` light/view pairs, ``C`` channels.
    wi, wo : array_like, shape (M, 3) or (T, M, 3)
        Unit directions in the local frame, shared by all texels or one set per texel.
    weight : array_like, shape (T, M) or (T, M, C), optional
        Per-sample weight; 0 drops a sample (a non-finite or missing pixel).
    config : SolverConfig
    sharding : microfit.maps.sharding.TexelSharding, optional
        Split the texels over devices (``T`` must be a multiple of the device count).
    workers : int, optional
        Without ``sharding``, on the CPU: host threads the lanes are split over (default
        :func:`cpu_workers`, the usable cores; 1 runs one program on all lanes).
    compiled : callable, optional
        ``compiled(jitted, static, *args)`` returns the executable (microfit's executable
        cache, :func:`microfit.fitting._compile.compiled`); default: compile in memory.
    lack_of_fit : bool, optional
        Test every texel for lack of fit (True), none (False), or, by default, when the
        texels share one geometry: their pairs of geometric neighbours are then found once
        (about 10 us a texel on the 2-core machine), where a geometry per texel is paired
        texel by texel on the host (120-250 us a texel, 2-5x the solve itself:
        ``benchmarks/results/maps.md``); an untested texel's test reads "not tested".

    Returns
    -------
    TexelFit
        Numpy arrays of ``T`` texels, with the lack-of-fit test of each
        (:mod:`microfit.solve.lackfit_batch`, on the host): a texel whose model does not
        describe its data (far outside the noise) is not ``converged``.
    """
    dtype = np.dtype(config.dtype)
    y = np.asarray(y, dtype)
    if y.ndim != 3:
        raise ValueError(f"y must have shape (texels, samples, channels), got {y.shape}")
    t, m, c = y.shape
    weight = np.ones((t, m, c), dtype) if weight is None else np.asarray(weight, dtype)
    if weight.ndim == 2:
        weight = np.broadcast_to(weight[:, :, None], (t, m, c))
    finite = np.isfinite(y)
    weight = np.where(finite, weight, 0.0).astype(dtype)
    y = np.where(finite, y, 0.0).astype(dtype)
    wi, wo = np.asarray(wi, dtype), np.asarray(wo, dtype)
    shared = wi.ndim == 2
    y, weight = np.ascontiguousarray(np.swapaxes(y, 1, 2)), np.ascontiguousarray(
        np.swapaxes(weight, 1, 2))
    with jax.enable_x64(config.dtype == "float64"):
        if sharding is not None and sharding.n_devices > 1:  # one device: the threads below
            if t % sharding.n_devices:
                raise ValueError(f"{t} texels do not split over {sharding.n_devices} devices")
            y, weight = (jax.device_put(a, sharding.lanes) for a in (y, weight))
            geo = sharding.replicated if shared else sharding.lanes
            wi, wo = (jax.device_put(a, geo) for a in (wi, wo))
            out = _fit_sharded(config, shared, sharding)(y, weight, wi, wo)
            return _judged(out, y, weight, wi, wo, lack_of_fit)
        parts = 1
        if jax.default_backend() == "cpu":
            parts = min(workers or cpu_workers(), -(-t // LANE_CHUNK))
        return _run_parts(y, weight, wi, wo, config=config, shared=shared, parts=parts,
                          compiled=compiled, lack_of_fit=lack_of_fit)
