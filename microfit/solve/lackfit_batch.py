"""The lack-of-fit test of :mod:`.lackfit` over a leading axis of tables (texels).

The rules, constants and verdict are :func:`~.lackfit.lack_of_fit`'s (without sigma: the
residuals' mean square against the local noise from the differences of geometric
neighbours), evaluated for ``T`` tables of ``M`` rows at once:

* tables that share their geometry (a capture without normal or tangent maps) are paired
  once (:func:`~.lackfit.geometric_pairs`, cached by the geometry's bytes);
* tables with a geometry each (normal-mapped texels, a rig, fit_batch's tables) are paired
  by :func:`texel_pairs`: the same candidates (Z-order neighbours on shifted grids), the same
  order (closest first, exact ties by the rows) and the same greedy matching as
  :func:`~.lackfit.geometric_pairs`, vectorised over the tables;
* the sums of the test come from the residuals of every table in one pass, and
  :func:`~.lackfit.neighbour_test` and :func:`~.lackfit.flag_codes` judge them.

A table that may hold exact duplicate rows (two rows of equal 64-bit row hashes, as
:func:`~.lackfit.distinct_rows` hashes them) is tested by :func:`~.lackfit.lack_of_fit`
itself, which tests each distinct row once: such tables are rare, and every other table
keeps all its rows there too.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .lackfit import (FLAGS, LackRows, flag_codes, geometric_pairs, grid_base,
                      grid_coordinates, lack_of_fit, morton_keys, neighbour_dict,
                      neighbour_test)

__all__ = ["LackOfFit", "lack_of_fit_batch", "texel_pairs", "untested"]


class LackOfFit(NamedTuple):
    """The lack-of-fit test of ``T`` tables (numpy arrays, leading axis: tables).

    ``tested`` is false where the test could not be made (fewer than 16 rows, fewer than 8
    pairs carrying noise, a residual at rounding level); the values are NaN there and the
    flag 0. ``flag``: 0 none, 1 warning, 2 not converged (:data:`~.lackfit.FLAGS`).
    """

    tested: np.ndarray
    flag: np.ndarray
    ratio: np.ndarray
    """The residual RMS over the local noise."""
    p_value: np.ndarray
    statistic: np.ndarray
    n_pairs: np.ndarray
    residual_rms: np.ndarray
    noise_rms: np.ndarray

    def record(self, k):
        """Table ``k``'s test as :func:`~.lackfit.lack_of_fit` gives it (a dict, or
        ``None`` when not tested)."""
        if not self.tested[k]:
            return None
        return neighbour_dict(self.n_pairs[k], self.statistic[k], self.ratio[k],
                              self.p_value[k], self.residual_rms[k], self.noise_rms[k])

    def count(self, name):
        """Tables flagged ``name`` (one of :data:`~.lackfit.FLAGS`)."""
        return int(np.sum(self.flag == FLAGS.index(name)))


def untested(t):
    """A :class:`LackOfFit` of ``t`` tables none of which was tested."""
    nan = np.full(t, np.nan)
    return LackOfFit(np.zeros(t, bool), np.zeros(t, np.int8), nan, nan.copy(), nan.copy(),
                     np.zeros(t, np.int64), nan.copy(), nan.copy())


def _row_hashes(wi, wo, values):
    """(T, M) 64-bit FNV-1a hashes of the rows ``(wi, wo, values)``, as
    :func:`~.lackfit.distinct_rows` computes them (a shared geometry's words hashed once)."""
    t, m = values.shape[:2]
    geo = np.concatenate([np.asarray(wi, np.float64), np.asarray(wo, np.float64)], axis=-1)
    geo = np.ascontiguousarray(geo + 0.0)
    vals = np.ascontiguousarray(np.asarray(values, np.float64) + 0.0)
    h = np.full(geo.shape[:-1], 0xCBF29CE484222325, np.uint64)
    prime = np.uint64(0x100000001B3)
    with np.errstate(over="ignore"):
        for words in (geo.view(np.uint64), vals.view(np.uint64)):
            h = np.broadcast_to(h, words.shape[:-1])
            for k in range(words.shape[-1]):
                h = (h ^ words[..., k]) * prime
    return h


def _maybe_duplicates(wi, wo, values):
    """(T,) tables with two rows of equal hash (possibly exact copies)."""
    h = np.sort(_row_hashes(wi, wo, values), axis=1)
    return np.any(h[:, 1:] == h[:, :-1], axis=1)


def _rows(a, idx):
    """``a[t, idx[t, k]]`` for 2-D ``a`` and ``idx`` (``np.take_along_axis`` without its
    general indexing: a flat gather)."""
    t, n = a.shape
    return a.ravel()[idx + (np.arange(t, dtype=np.int64) * n)[:, None]]


def _rank(d, bits):
    """Per table, the positions of ``d`` (T, D; candidates in row order, padding ``inf``)
    closest first, ties in position order: what ``np.lexsort((j, i, d))`` gives for
    candidates sorted by their rows ``(i, j)``.

    One int64 key per candidate, sorted: the bits of ``d >= 0`` (monotone as integers)
    without their lowest ``bits`` bits, and the position in those bits. Tables where that
    truncation changed the order are sorted exactly instead.
    """
    low = (1 << bits) - 1
    pos = np.arange(d.shape[1], dtype=np.int64)
    key = np.sort(((d.view(np.int64) >> bits) << bits) | pos, axis=1)
    rank = key & low
    dr = _rows(d, rank)
    close = np.flatnonzero(np.any(dr[:, 1:] < dr[:, :-1], axis=1))
    if close.size:
        rank[close] = np.argsort(d[close], axis=1, kind="stable")
    return rank


def _greedy(a, b, m):
    """Per table, the greedy matching of candidates ``(a, b)`` (T, K; row ``m`` is padding,
    never free) taken in column order (kept when both rows are free): a (T, K) mask.
    Sequential over the columns, vectorised over the tables (for one table the pairs of
    :func:`~.lackfit.greedy_matching`)."""
    t, k = a.shape
    base = (np.arange(t, dtype=np.int64) * (m + 1))[None, :]
    fa, fb = a.T + base, b.T + base
    free = np.ones((t, m + 1), bool)
    free[:, m] = False
    free = free.ravel()
    keep = np.zeros((k, t), bool)
    for col in range(k):
        x, y = fa[col], fb[col]
        ok = free[x] & free[y]
        if ok.any():
            keep[col] = ok
            free[x[ok]] = False
            free[y[ok]] = False
        if col % 32 == 31 and free.reshape(t, m + 1).sum(axis=1).max() <= 1:
            break
    return keep.T


#: Candidates :func:`texel_pairs` handles at once (its intermediates are ~100 bytes per
#: candidate; ``shifts * (window * M - window (window + 1) / 2)`` candidates per texel).
_CHUNK_CANDIDATES = 1 << 22


def texel_pairs(wi, wo, shifts=4, window=3):
    """:func:`~.lackfit.geometric_pairs` of ``T`` tables of ``M`` rows each at once.

    ``wi``, ``wo``: (T, M, 3). Returns ``(first, second, valid)``, each (T, M // 2): table
    ``t``'s pairs are ``first[t, valid[t]]``, ``second[t, valid[t]]``, in the order
    ``geometric_pairs(wi[t], wo[t])`` gives them.

    The candidates of every table (Z-order neighbours on shifted grids) are sorted by their
    rows, which drops the copies (a pair found on several grids); per table they are ranked
    by distance (exact ties in row order, as the scalar's) and matched greedily.
    """
    wi, wo = np.asarray(wi, np.float64), np.asarray(wo, np.float64)
    t, m = wi.shape[:2]
    step = max(1, _CHUNK_CANDIDATES // max(1, shifts * window * m))
    if t > step:
        parts = [texel_pairs(wi[k:k + step], wo[k:k + step], shifts, window)
                 for k in range(0, t, step)]
        return tuple(np.concatenate(p) for p in zip(*parts))
    x = np.concatenate([wi[..., :2], wo[..., :2]], axis=-1)
    base = grid_base(x)
    rows = np.arange(m, dtype=np.int64)
    codes = []
    for k in range(shifts):
        # (a Z-order sort with the row index as the tie-break, as np.lexsort of the scalar)
        key = morton_keys(grid_coordinates(x, k, shifts, base))
        order = np.sort(key * m + rows, axis=1) % m
        for off in range(1, window + 1):
            a, b = order[:, :-off], order[:, off:]
            codes.append(np.minimum(a, b) * m + np.maximum(a, b))
    # The distinct candidates of each table, in row order (i, j): a pair found on several
    # grids once.
    codes = np.concatenate(codes, axis=1).astype(np.int32 if m * m < 2**31 else np.int64)
    codes.sort(axis=1)
    copies = np.zeros(codes.shape, bool)
    copies[:, 1:] = codes[:, 1:] == codes[:, :-1]
    codes[copies] = m * m  # after every pair of rows
    codes.sort(axis=1)
    width = int(np.max(np.sum(~copies, axis=1))) if codes.size else 0
    codes = codes[:, :width]
    valid = codes < m * m
    first = (np.arange(t, dtype=np.int64) * m)[:, None]
    a = np.where(valid, codes // m, m)  # padding: row m, never free
    b = np.where(valid, codes % m, m)
    fi, fj = np.where(valid, a + first, 0), np.where(valid, b + first, 0)
    dist = 0.0  # per component, in the scalar's order of summation
    for c in range(3):
        gc, oc = wi[..., c].ravel(), wo[..., c].ravel()
        dist = dist + ((gc[fi] - gc[fj]) ** 2 + (oc[fi] - oc[fj]) ** 2)
    d = np.where(valid, dist, np.inf)
    rank = _rank(d, max(1, (width - 1).bit_length()))
    a, b = _rows(a.astype(np.int64), rank), _rows(b.astype(np.int64), rank)
    keep = _greedy(a, b, m)
    half = m // 2
    kt, kk = np.nonzero(keep)
    place = np.arange(kt.size) - np.searchsorted(kt, kt)  # place among its table's pairs
    first = np.zeros((t, half), np.int64)
    second = np.zeros((t, half), np.int64)
    valid = np.zeros((t, half), bool)
    first[kt, place], second[kt, place], valid[kt, place] = a[kt, kk], b[kt, kk], True
    return first, second, valid


def lack_of_fit_batch(residuals, weights, wi, wo, values=None):
    """:func:`~.lackfit.lack_of_fit` without sigma of ``T`` tables (:class:`LackOfFit`).

    ``residuals``, ``weights`` (floor weights ``y / (y + eps)``; 0 for a dropped sample) and
    ``values`` (the data, for the duplicate rule; ``None``: no row is a duplicate, as for
    ``LackRows(values=None)``): (T, M, C). ``wi``, ``wo``: (M, 3) shared by every table, or
    (T, M, 3). Table ``k``'s verdict is ``lack_of_fit(..., LackRows(residuals[k],
    weights[k], wi[k], wo[k], values[k]))``'s.
    """
    r = np.asarray(residuals, np.float64)
    w = np.asarray(weights, np.float64)
    t, m, _ = r.shape
    wi, wo = np.asarray(wi), np.asarray(wo)
    shared = wi.ndim == 2
    out = untested(t)
    if m < 16 or t == 0:
        return out
    if shared:
        i, j = geometric_pairs(wi, wo)
        ri, rj, use = r[:, i], r[:, j], (w[:, i] > 0.5) & (w[:, j] > 0.5)
    else:
        i, j, valid = texel_pairs(wi, wo)
        base = (np.arange(t, dtype=np.int64) * m)[:, None]
        fi, fj = i + base, j + base
        rf, wf = r.reshape(t * m, -1), w.reshape(t * m, -1)
        ri, rj = rf[fi], rf[fj]
        use = (wf[fi] > 0.5) & (wf[fj] > 0.5) & valid[..., None]
    n = use.sum(axis=(1, 2))
    d2 = np.sum(np.where(use, (ri - rj) ** 2, 0.0), axis=(1, 2))
    s2 = np.sum(np.where(use, (ri + rj) ** 2, 0.0), axis=(1, 2))
    tested, statistic, ratio, p, res_rms, noise_rms = neighbour_test(d2, s2, n)
    out = LackOfFit(tested, flag_codes(ratio, p), ratio, p, statistic,
                    np.asarray(n, np.int64), res_rms, noise_rms)
    if values is not None:
        for k in np.flatnonzero(_maybe_duplicates(wi, wo, values)):
            rec = lack_of_fit(0.0, 0, 0.0, False, LackRows(
                r[k], w[k], wi if shared else wi[k], wo if shared else wo[k],
                np.asarray(values[k])))
            _put(out, k, rec)
    return out


def _put(out, k, rec):
    """Table ``k`` of ``out`` set to the scalar test's record ``rec`` (in place)."""
    out.tested[k] = rec is not None
    if rec is None:
        out.flag[k], out.n_pairs[k] = 0, 0
        for a in (out.ratio, out.p_value, out.statistic, out.residual_rms, out.noise_rms):
            a[k] = np.nan
        return
    out.flag[k] = FLAGS.index(rec["flag"])
    out.ratio[k], out.p_value[k], out.statistic[k] = rec["ratio"], rec["p_value"], \
        rec["statistic"]
    out.n_pairs[k], out.residual_rms[k], out.noise_rms[k] = rec["n_pairs"], \
        rec["residual_rms"], rec["noise_rms"]
