"""The prepared problem of a fit: a table's data as device arrays, computed once per table.

Everything that does not depend on the parameters (half vectors, cosines, the log of the
data, the per-sample scale) is computed here once, not at every solver step. The residual is
evaluated per channel on 1-D arrays (XLA:CPU reduces three 1-D arrays much faster than one
``(N, 3)`` array) and scaled by ``norm = 1/sqrt(N C)``, so the objective is a mean square
whatever the table size.
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import numpy as np

from ..data import MeasurementTable
from ..model import geometry
from . import _compile
from .losses import data_term

__all__ = ["LOG_FLOOR", "COARSE_SIZE", "BATCH_AXES", "Problem", "prepare", "prepare_stacked",
           "host_terms", "subsample", "subsample_rows", "to_device"]

#: Default log floor, relative to each channel's largest value.
LOG_FLOOR = 1e-6

#: Tables larger than this are fitted coarse to fine (a subsample of this size first).
COARSE_SIZE = 2000


class Problem(NamedTuple):
    """The data of one fit (or, from :func:`prepare_stacked`, of a stack of fits).

    ``y``, ``term`` and ``scale`` are tuples of per-channel 1-D arrays (``scale`` and
    ``cos_i`` are scalars when the table has no sigma and no weight, resp. the loss is not
    the cosine loss). Stacked problems carry a leading batch axis on every field but
    :attr:`BATCH_AXES`' ``None`` ones.
    """

    fixed: dict
    """Fixed parameter values (constrained)."""
    geo: object
    """:func:`microfit.model.geometry` of the table's directions."""
    y: tuple
    """The measured values, per channel."""
    term: tuple
    """The parameter-independent part of the residual (:func:`~.losses.data_term`)."""
    eps: object
    """The log floor, per channel."""
    cos_i: object
    """``cos theta_i`` per sample (cosine loss), else 1."""
    scale: tuple
    """Per-sample residual factor, per channel (sigma, weight), or 1."""
    cauchy_c: object
    """Cauchy scale of the robust loss (1 otherwise)."""
    norm: object
    """Residual normalisation ``1/sqrt(N C)`` (1 for a log-likelihood)."""


#: vmap axes of the fields of a stacked :class:`Problem`.
BATCH_AXES = Problem(None, 0, 0, 0, 0, 0, 0, None, None)


def host_terms(table, loss, log_floor):
    """The log floor ``eps`` (per channel) and the per-sample ``scale`` (or ``None``)."""
    y = table.values
    c = y.shape[1]
    if log_floor is None:
        peak = np.array([y[:, k].max() for k in range(c)])  # 8x faster than axis=0
        eps = LOG_FLOOR * np.where(peak > 0, peak, 1.0)
    else:
        eps = np.broadcast_to(np.asarray(log_floor, np.float64), (c,)).copy()
    scale = None
    if table.sigma is not None:
        if loss == "sigma":
            scale = 1.0 / table.sigma
        elif loss in ("log", "relative", "robust"):
            scale = (y + eps) / table.sigma
        else:  # cosine with known sigma on y: the ML residual is (f - y) / sigma
            scale = 1.0 / (table.sigma * np.maximum(table.wi[:, 2:3], 1e-12))
    elif loss == "sigma":
        raise ValueError("loss='sigma' needs per-sample sigma in the table")
    if table.weight is not None:
        scale = (1.0 if scale is None else scale) * np.sqrt(table.weight)[:, None]
    return eps, scale


def prepare(table, loss, fixed, log_floor, cauchy_c, dtype):
    """The :class:`Problem` of ``table`` under ``loss`` as ``dtype`` device arrays."""
    return _prepare([table], loss, fixed, log_floor, cauchy_c, dtype, stacked=False)


def prepare_stacked(tables, loss, fixed, log_floor, cauchy_c, dtype):
    """:func:`prepare` of equally sized tables with a leading batch axis (one device transfer
    and one compiled preparation for all of them)."""
    return _prepare(tables, loss, fixed, log_floor, cauchy_c, dtype, stacked=True)


def _prepare(tables, loss, fixed, log_floor, cauchy_c, dtype, stacked):
    n, c = tables[0].values.shape
    host = [host_terms(t, loss, log_floor) for t in tables]
    eps = np.stack([e for e, _ in host])
    to = partial(to_device, dtype=dtype)
    stack = lambda xs: np.stack(xs) if stacked else xs[0]  # noqa: E731
    wi, wo, y = (stack([getattr(t, k) for t in tables]) for k in ("wi", "wo", "values"))
    prep = _device_terms_stacked if stacked else _device_terms
    geo, y_cols, term, cos_i = _compile.call(prep, dict(loss=loss), to(wi), to(wo), to(y),
                                             to(stack(list(eps))))
    batch = (len(tables),) if stacked else ()
    if all(s is None for _, s in host):
        scale_cols = tuple(jax.numpy.ones(batch, dtype) for _ in range(c))
    else:
        scale = stack([np.ones((n, c)) if s is None else np.broadcast_to(s, (n, c))
                       for _, s in host])
        scale_cols = tuple(to(scale[..., k]) for k in range(c))
    return Problem(
        fixed={k: to(v) for k, v in fixed.items()},
        geo=geo,
        y=y_cols,
        term=term,
        eps=to(stack(list(eps))),
        cos_i=cos_i if loss == "cosine" else jax.numpy.ones(batch, dtype),
        scale=scale_cols,
        cauchy_c=to(1.0 if cauchy_c is None else cauchy_c),
        norm=to(1.0 / math.sqrt(n * c)),
    )


def to_device(x, dtype):
    """``x`` on the default device as ``dtype`` (``jax.device_put`` of a host array is ~4x
    faster than ``jnp.asarray`` for large tables)."""
    if isinstance(x, jax.Array):
        return x.astype(dtype)
    return jax.device_put(np.asarray(x, dtype=np.dtype(dtype)))


def _device_terms_impl(wi, wo, y, eps, *, loss):
    """Geometry (:func:`microfit.model.geometry`), per-channel data and data terms."""
    y_cols = tuple(y[:, k] for k in range(y.shape[1]))
    term = tuple(data_term(loss, yc, eps[k]) for k, yc in enumerate(y_cols))
    return geometry(wi, wo), y_cols, term, wi[:, 2]


_device_terms = jax.jit(_device_terms_impl, static_argnames="loss")


@partial(jax.jit, static_argnames="loss")
def _device_terms_stacked(wi, wo, y, eps, *, loss):
    """:func:`_device_terms_impl` of a stack of tables."""
    return jax.vmap(partial(_device_terms_impl, loss=loss))(wi, wo, y, eps)


def subsample_rows(n_samples, n, seed):
    """Sorted indices of a random subsample of ``n`` of ``n_samples`` rows (``None``: all,
    when there are no more than ``n``)."""
    if n_samples <= n:
        return None
    return np.sort(np.random.default_rng(seed).choice(n_samples, n, replace=False))


def subsample(table, n, seed, idx=None):
    """A table of ``n`` random rows of ``table`` (or of the rows ``idx``); ``table`` itself
    when it has no more than ``n``."""
    idx = subsample_rows(table.n_samples, n, seed) if idx is None else idx
    if idx is None:
        return table
    return MeasurementTable(
        wi=table.wi[idx],
        wo=table.wo[idx],
        values=table.values[idx],
        sigma=None if table.sigma is None else table.sigma[idx],
        weight=None if table.weight is None else table.weight[idx],
        channels=table.channels,
    )
