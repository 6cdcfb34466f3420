"""The prepared problem of a fit: a table's data as device arrays, computed once per table.

Everything that does not depend on the parameters (half vectors, cosines, the log of the
data, the per-sample scale) is computed here once, not at every solver step. The residual is
evaluated per channel on 1-D arrays (XLA:CPU reduces three 1-D arrays much faster than one
``(N, 3)`` array) and scaled by ``norm = 1/sqrt(N C)``, so the objective is a mean square
whatever the table size.
"""

from __future__ import annotations

import math
from functools import lru_cache, partial
from typing import NamedTuple

import jax
import numpy as np

from ..data import MeasurementTable
from ..model import geometry
from ..solve.constants import LOG_FLOOR, floor_eps
from .. import cache

__all__ = ["LOG_FLOOR", "COARSE_SIZE", "BATCH_AXES", "gather_lanes", "CHUNK_ROWS", "Problem",
           "Chunks", "prepare", "prepare_chunks", "prepare_stacked", "host_terms", "subsample",
           "subsample_rows", "to_device", "bucket_size", "MIN_BUCKET", "MIN_TABLES"]

#: (``LOG_FLOOR``, the default log floor relative to each channel's largest value, is
#: :data:`microfit.solve.constants.LOG_FLOOR`, re-exported here.)

#: Tables larger than this are fitted coarse to fine (a subsample of this size first).
COARSE_SIZE = 2000


class Problem(NamedTuple):
    """The data of one fit (or, from :func:`prepare_stacked`, of a stack of fits).

    ``y`` and ``scale`` are tuples of per-channel 1-D arrays (``scale`` ones when the table
    has no sigma and no weight: one program for both); ``cos_i`` and ``rows`` are scalars
    when the loss is not the cosine loss, resp. the table is not padded. Stacked problems carry a leading batch
    axis on every field whose :data:`BATCH_AXES` entry is 0.
    """

    fixed: dict
    """Fixed parameter values (constrained)."""
    geo: object
    """:func:`microfit.model.geometry` of the table's directions."""
    y: tuple
    """The measured values, per channel."""
    eps: object
    """The log floor, per channel."""
    cos_i: object
    """``cos theta_i`` per sample (cosine loss), else 1."""
    scale: tuple
    """Per-sample residual factor, per channel (sigma, weight), or 1."""
    cauchy_c: object
    """Cauchy scale of the robust loss (1 otherwise)."""
    norm: object
    """Residual normalisation ``1/sqrt(N C)`` of the table's ``N`` rows (1 for a
    log-likelihood)."""
    rows: object = 1.0
    """Per row 1, and 0 for the padding rows of a padded table (:func:`bucket_size`)."""
    n_res: object = 0.0
    """The number of residuals ``N C`` of the table (without padding)."""


class Chunks(NamedTuple):
    """A table's :class:`Problem` as consecutive chunks of :data:`CHUNK_ROWS` rows (the last
    padded with zero-weight rows): the normal equations and every other sum over the rows are
    sums over the chunks, so one program compiled for a chunk serves a table of any size."""

    parts: tuple
    """The chunks, a :class:`Problem` each (normalised by the whole table's ``N C``)."""
    n_rows: int
    """The table's row count (without padding)."""
    n_res: float
    """The table's residual count ``N C``."""


#: The rows of one chunk (:func:`prepare_chunks`): a table of at most this many rows (the
#: coarse stage's subsample of :data:`COARSE_SIZE` included) is one chunk, a larger one
#: several; the solve loops on the host over one compiled chunk program either way.
CHUNK_ROWS = 2048

#: vmap axes of the fields of a stacked :class:`Problem`.
BATCH_AXES = Problem(None, 0, 0, 0, 0, 0, None, None, 0, None)


def gather_lanes(problem, lanes):
    """The tables ``lanes`` (an index array) of a stacked :class:`Problem`: every batched
    field (:data:`BATCH_AXES`) indexed by ``lanes``, the shared ones as they are."""
    return type(problem)(*(
        a if axis is None else jax.tree_util.tree_map(lambda x: x[lanes], a)
        for a, axis in zip(problem, BATCH_AXES)
    ))

#: The smallest row bucket of a padded problem.
MIN_BUCKET = 64
#: The fewest tables a batch's stacked programs are compiled for (``bucket_size(n,
#: MIN_TABLES)`` tables: a batch of 2, 3 or 6 tables runs the programs of 8).
MIN_TABLES = 8


def bucket_size(n, smallest=MIN_BUCKET):
    """The padded row count of a table of ``n`` rows: the smallest ``2^k`` or ``3 2^(k-1)``
    that holds them (at least ``smallest``), so that a program compiled for one table
    serves every table of a similar size, with at most a third of the rows padding. (The
    same rule pads a batch's table count: :data:`MIN_TABLES`.)"""
    size = smallest
    while size < n:
        size = size * 3 // 2 if size & (size - 1) == 0 else size // 3 * 4
    return size


def host_terms(table, loss, log_floor):
    """The log floor ``eps`` (per channel) and the per-sample ``scale`` (or ``None``)."""
    y = table.values
    c = y.shape[1]
    if log_floor is None:
        peak = np.array([y[:, k].max() for k in range(c)])  # 8x faster than axis=0
        eps = floor_eps(peak)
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


def prepare(table, loss, fixed, log_floor, cauchy_c, dtype, *, pad=False):
    """The :class:`Problem` of ``table`` under ``loss`` as ``dtype`` device arrays.

    ``pad=True`` pads the rows to :func:`bucket_size` with copies of the first row of zero
    weight (``rows = 0``): every sum over the rows is unchanged, and the programs that take
    the problem depend on the bucket, not on the table's row count. ``pad=n`` (an int) pads
    to exactly ``n`` rows.
    """
    return _prepare([table], loss, fixed, log_floor, cauchy_c, dtype, stacked=False, pad=pad)


def prepare_chunks(table, loss, fixed, log_floor, cauchy_c, dtype):
    """:func:`prepare` of ``table`` as :class:`Chunks` of :data:`CHUNK_ROWS` rows."""
    n, c = table.values.shape
    size = -(-n // CHUNK_ROWS) * CHUNK_ROWS
    matrix, eps, shared, spec = _host_data([table], loss, fixed, log_floor, cauchy_c, dtype,
                                           stacked=False, size=size, mask=True)
    # Per chunk one transfer and one run of the row program (shared by every configuration);
    # the table's shared data transferred once.
    part = jax.device_put(_table_part(eps, shared, np.ones((), matrix.dtype), spec=spec))
    blocks = jax.device_put([matrix[i:i + CHUNK_ROWS] for i in range(0, size, CHUNK_ROWS)])
    program = cache.compiled(_rows_jit, dict(cols=spec[0]), blocks[0])
    parts = tuple(_assemble(program(block), part, loss=loss) for block in blocks)
    return Chunks(parts=parts, n_rows=n, n_res=float(n * c))


def prepare_stacked(tables, loss, fixed, log_floor, cauchy_c, dtype, *, pad=False):
    """:func:`prepare` of equally sized tables with a leading batch axis (one device transfer
    for all of them)."""
    return _prepare(tables, loss, fixed, log_floor, cauchy_c, dtype, stacked=True, pad=pad)


def _padded(x, size):
    """``x`` with rows appended up to ``size``: copies of its first row."""
    if len(x) == size:
        return x
    return np.concatenate([x, np.broadcast_to(x[:1], (size - len(x),) + x.shape[1:])])


def _prepare(tables, loss, fixed, log_floor, cauchy_c, dtype, stacked, pad):
    n = tables[0].n_samples
    size = n if pad is False else bucket_size(n) if pad is True else int(pad)
    if size < n:
        raise ValueError(f"pad={pad} is less than the table's {n} rows")
    # A fixed size (an int) always carries the row mask, so that its programs are the same
    # whether or not this table needed padding.
    matrix, eps, shared, spec = _host_data(tables, loss, fixed, log_floor, cauchy_c, dtype,
                                           stacked, size,
                                           mask=size > n or not isinstance(pad, bool))
    one = np.ones(matrix.shape[:-2], matrix.dtype)  # per table of a stack (its batch axis)
    if isinstance(pad, bool) or stacked:  # (sizes that vary: on the host, no program)
        return jax.device_put(_assemble(_rows(matrix, cols=spec[0]),
                                        _table_part(eps, shared, one, spec=spec), loss=loss))
    # A fixed size (the grid's rows: one per fit) through the row program, as the chunks:
    # its ~25 fields transferred one by one cost ~8 ms a fit (measured), the program ~1.
    part = jax.device_put(_table_part(eps, shared, one, spec=spec))
    block = jax.device_put(matrix)
    return _assemble(cache.call(_rows_jit, dict(cols=spec[0]), block), part, loss=loss)


def _host_data(tables, loss, fixed, log_floor, cauchy_c, dtype, stacked, size, mask):
    """The host arrays of a :class:`Problem` (per-row matrix padded to ``size`` rows, with
    the row mask if ``mask``; the log floor; the shared vector) and their static layout."""
    n, c = tables[0].values.shape
    host = [host_terms(t, loss, log_floor) for t in tables]
    npdt = np.dtype(dtype)
    stack = lambda xs: np.stack(xs) if stacked else xs[0]  # noqa: E731
    # Everything per row in one (size, K) matrix, the fixed values and scalars in one
    # vector: three host-to-device transfers, however many fields (each costs ~50 us).
    columns = [stack([_padded(np.asarray(getattr(t, k), npdt), size) for t in tables])
               for k in ("wi", "wo", "values")]
    # The scale always a column (ones without sigma or weights): a table with sigma and one
    # without run the same programs (they compiled twice; the multiply costs nothing).
    columns.append(stack([_padded(np.ones((n, c), npdt) if s is None else
                                  np.broadcast_to(s, (n, c)).astype(npdt), size)
                          for _, s in host]))
    names = ["wi", "wo", "values", "scale"]
    if mask:
        rows = np.zeros((size, 1), npdt)
        rows[:n] = 1.0
        columns.append(stack([rows] * len(tables)))
        names.append("rows")
    widths = [col.shape[-1] for col in columns]
    spec = (tuple(zip(names, np.cumsum([0] + widths[:-1]).tolist(), widths)),
            tuple((k, np.shape(v)) for k, v in fixed.items()))
    shared = np.concatenate([np.ravel(np.asarray(v, npdt)) for v in fixed.values()]
                            + [np.array([1.0 if cauchy_c is None else cauchy_c,
                                         1.0 / math.sqrt(n * c), n * c], npdt)])
    eps = stack([np.asarray(e, npdt) for e, _ in host])
    return np.concatenate(columns, axis=-1), eps, shared, spec


class _Rows(NamedTuple):
    """The per-row part of a :class:`Problem` (:func:`_rows`): what depends on the rows only."""

    geo: object
    y: tuple
    scale: tuple
    """Per channel (ones without sigma or weights)."""
    rows: object
    """The row mask, or ``None`` (no column)."""
    cos_theta_i: object
    """``wi[..., 2]`` (the cosine loss's factor)."""


def _rows(matrix, *, cols, xp=np):
    """The per-row fields of ``matrix`` (``cols``: name, first column, width), a table or a
    stack of them (leading axes): the geometry, the values, the scale and the row mask."""
    field = {name: matrix[..., start:start + width] for name, start, width in cols}
    split = lambda a: tuple(a[..., k] for k in range(a.shape[-1]))  # noqa: E731
    wi = field["wi"]
    return _Rows(
        geo=geometry(split(wi), split(field["wo"]), dtype=matrix.dtype, xp=xp),
        y=split(field["values"]),
        scale=split(field["scale"]),
        rows=field["rows"][..., 0] if "rows" in field else None,
        cos_theta_i=wi[..., 2],
    )


#: :func:`_rows` as one compiled program per (column layout, dtype, chunk): shared by every
#: loss, fixed set and model configuration.
_rows_jit = jax.jit(partial(_rows, xp=jax.numpy), static_argnames=("cols",))


class _Table(NamedTuple):
    """The part of a :class:`Problem` shared by all of a table's rows (:func:`_table_part`)."""

    fixed: dict
    eps: object
    cauchy_c: object
    norm: object
    n_res: object
    one: object
    """1 per table, for the per-row fields a table does not carry."""


def _table_part(eps, shared, one, *, spec):
    """The shared part from the host data (``shared``: the fixed values, ``spec[1]`` their
    names and shapes, then the Cauchy scale, the norm and the residual count)."""
    fixed, start = {}, 0
    for name, shape in spec[1]:
        size = int(np.prod(shape))
        fixed[name] = shared[start:start + size].reshape(shape)
        start += size
    return _Table(fixed, eps, shared[start], shared[start + 1], shared[start + 2], one)


def _assemble(rows, table, *, loss):
    """The :class:`Problem` of a table's per-row and shared parts (no arithmetic)."""
    return Problem(
        fixed=table.fixed,
        geo=rows.geo,
        y=rows.y,
        eps=table.eps,
        cos_i=rows.cos_theta_i if loss == "cosine" else table.one,
        scale=rows.scale,
        cauchy_c=table.cauchy_c,
        norm=table.norm,
        rows=table.one if rows.rows is None else rows.rows,
        n_res=table.n_res,
    )


def to_device(x, dtype):
    """``x`` on the default device as ``dtype`` (``jax.device_put`` of a host array is ~4x
    faster than ``jnp.asarray`` for large tables)."""
    if isinstance(x, jax.Array):
        return x.astype(dtype)
    return jax.device_put(np.asarray(x, dtype=np.dtype(dtype)))


def subsample_rows(n_samples, n, seed):
    """Sorted indices of a random subsample of ``n`` of ``n_samples`` rows (``None``: all,
    when there are no more than ``n``); read-only, cached (a fit's fixed cost)."""
    if n_samples <= n:
        return None
    return _subsample_rows(int(n_samples), int(n), int(seed))


@lru_cache(maxsize=64)
def _subsample_rows(n_samples, n, seed):
    idx = np.sort(np.random.default_rng(seed).choice(n_samples, n, replace=False))
    idx.setflags(write=False)
    return idx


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
