"""The lack-of-fit test: is the residual consistent with the noise?

With sigma given: the chi-square ``n_res rss`` against ``dof`` degrees of freedom, its reduced
value and p-value (Wilson-Hilferty). Without sigma, from the fit's residuals and the rows'
geometry: the rows are paired with geometric neighbours (:func:`geometric_pairs`; the row
order plays no part), and the local noise is estimated from the pairs' differences
(``sigma^2 ~ mean (r_i - r_j)^2 / 2``: a misfit that varies smoothly with the geometry
cancels there) against the residuals' own mean square -- von Neumann's successive-difference
idea with neighbours in the geometry instead of the measurement order. Either way
``ratio`` is the residual RMS over the noise level. A warning needs both ``p < LACK_OF_FIT_P``
and an effect that matters, ``ratio >= LACK_OF_FIT_MIN_RATIO``; ``ratio > LACK_OF_FIT_RATIO``
with ``p < LACK_OF_FIT_P_FAIL`` is **not converged**. Exact duplicate rows are tested once
(:func:`duplicate_rows` counts them for the fit's warning: they shrink the standard errors
without adding information).

References
----------
J. von Neumann, "Distribution of the ratio of the mean square successive difference to the
variance", Ann. Math. Statist. 12 (1941) 367-395; E. B. Wilson, M. M. Hilferty, "The
distribution of chi-square", PNAS 17 (1931) 684-688.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = ["LACK_OF_FIT_P", "LACK_OF_FIT_MIN_RMS", "LACK_OF_FIT_RATIO", "LACK_OF_FIT_P_FAIL",
           "LACK_OF_FIT_MIN_RATIO", "FAIL", "WARNING", "FLAGS", "NONE_CODE", "WARNING_CODE",
           "FAIL_CODE", "NEIGHBOUR_TEST", "LackRows", "chi2_sf", "flag", "flag_codes",
           "neighbour_test", "neighbour_dict", "lack_of_fit", "lack_text", "geometric_pairs",
           "greedy_matching", "morton_keys", "grid_coordinates", "grid_base", "distinct_rows",
           "duplicate_rows"]

#: Lack-of-fit p-value below which the fit warns.
LACK_OF_FIT_P = 1e-3
#: Without sigma, a residual RMS below this (in the loss's units: 1e-6 is 1e-4 % in log
#: units, far below any measurement's noise) is the solver's or rounding's, not the
#: model's: no lack-of-fit test is made.
LACK_OF_FIT_MIN_RMS = 1e-6
#: Lack of fit that makes a fit not converged: residual RMS over the noise above
#: ``LACK_OF_FIT_RATIO`` with a p-value below ``LACK_OF_FIT_P_FAIL``.
LACK_OF_FIT_RATIO = 2.0
LACK_OF_FIT_P_FAIL = 1e-6
#: The effect size a warning needs besides a small p: the residual RMS at least this many
#: times the noise (a misfit of ``sqrt(1.25^2 - 1) = 0.75`` noise levels RMS). A large table
#: makes a misfit of a few percent of the noise significant (the bundled brushed-aluminium
#: table: RMS 1.1x the noise at p = 1e-9 for its own generating model); that is no reason to
#: distrust the model.
LACK_OF_FIT_MIN_RATIO = 1.25
#: The flags of a test.
FAIL = "far outside the noise"
WARNING = "warning"


class LackRows(NamedTuple):
    """The rows of one table :func:`lack_of_fit` tests without sigma: the fit's
    ``residuals`` and floor ``weights`` (N, C) (a pair counts in a channel where both
    weights exceed 0.5), the directions ``wi``, ``wo`` (N, 3), and the data ``values``
    (N, C; exact duplicate rows are tested once) or ``None``."""

    residuals: np.ndarray
    weights: np.ndarray
    wi: np.ndarray
    wo: np.ndarray
    values: np.ndarray | None = None


def chi2_sf(x, k):
    """Upper tail of the chi-square distribution with ``k`` degrees of freedom
    (Wilson-Hilferty cube-root normal approximation)."""
    if k <= 0:
        return math.nan
    t = ((x / k) ** (1.0 / 3.0) - (1.0 - 2.0 / (9.0 * k))) / math.sqrt(2.0 / (9.0 * k))
    return 0.5 * math.erfc(t / math.sqrt(2.0))


#: The flags by code (:func:`flag_codes`): 0 none, 1 :data:`WARNING`, 2 :data:`FAIL`.
FLAGS = ("none", WARNING, FAIL)
#: The codes of :data:`FLAGS`.
NONE_CODE, WARNING_CODE, FAIL_CODE = 0, 1, 2


def flag_codes(ratio, p):
    """The flag of each test by code (0 ``"none"``, 1 :data:`WARNING`, 2 :data:`FAIL`; NaN
    ratios and p-values give 0), over arrays: the rule of :func:`flag`."""
    ratio, p = np.asarray(ratio, np.float64), np.asarray(p, np.float64)
    warn = (p < LACK_OF_FIT_P) & (ratio >= LACK_OF_FIT_MIN_RATIO)
    fail = warn & (ratio > LACK_OF_FIT_RATIO) & (p < LACK_OF_FIT_P_FAIL)
    return np.where(fail, FAIL_CODE, np.where(warn, WARNING_CODE, NONE_CODE)).astype(np.int8)


def flag(ratio, p):
    """``"none"``, :data:`WARNING` (``p < LACK_OF_FIT_P`` and the residual RMS at least
    ``LACK_OF_FIT_MIN_RATIO`` times the noise) or :data:`FAIL` (ratio above
    ``LACK_OF_FIT_RATIO`` with ``p < LACK_OF_FIT_P_FAIL``)."""
    return FLAGS[int(flag_codes(ratio, p))]


_ERFC = np.frompyfunc(math.erfc, 1, 1)


def neighbour_test(d2, s2, m):
    """The neighbour-difference test from its sums, over arrays (one entry per table).

    ``d2 = sum (r_i - r_j)^2`` and ``s2 = sum (r_i + r_j)^2`` over the ``m`` paired residuals
    that carry noise. Returns ``(tested, statistic, ratio, p_value, residual_rms,
    noise_rms)``; an entry is not tested (NaN values) with fewer than 8 pairs, a zero sum,
    or a residual RMS below :data:`LACK_OF_FIT_MIN_RMS` (the solver's or rounding's).
    """
    d2, s2 = np.asarray(d2, np.float64), np.asarray(s2, np.float64)
    m = np.asarray(m, np.float64)
    ss = 0.5 * (d2 + s2)  # the residuals' own sum of squares over the paired rows
    ok = (m >= 8) & (ss > 0) & (d2 > 0)
    safe_m, safe_ss = np.where(ok, m, 1.0), np.where(ok, ss, 1.0)
    residual_rms = np.sqrt(safe_ss / (2 * safe_m))
    ok &= residual_rms >= LACK_OF_FIT_MIN_RMS
    # Under independent noise D = sum d^2 and S = sum s^2 are independent 2 sigma^2 chi^2_m:
    # eta = 2 D / (D + S) = 2 Beta(m/2, m/2), mean 1, variance 1 / (m + 1). A misfit shared
    # by the two rows of a pair adds to S only: eta falls.
    eta = np.where(ok, d2, 1.0) / safe_ss
    zscore = (1.0 - eta) * np.sqrt(safe_m + 1.0)
    p = 0.5 * np.asarray(_ERFC(zscore / math.sqrt(2.0)), np.float64)
    nan = np.nan
    return (ok, np.where(ok, eta, nan), np.where(ok, np.sqrt(1.0 / eta), nan),
            np.where(ok, p, nan), np.where(ok, residual_rms, nan),
            np.where(ok, np.sqrt(np.where(ok, d2, 0.0) / (2 * safe_m)), nan))


def neighbour_dict(m, statistic, ratio, p_value, residual_rms, noise_rms):
    """The test's record (:func:`lack_of_fit`'s dict) from one table's values."""
    return dict(test=NEIGHBOUR_TEST, statistic=float(statistic), ratio=float(ratio),
                p_value=float(p_value), n_pairs=int(m), residual_rms=float(residual_rms),
                noise_rms=float(noise_rms), flag=flag(ratio, p_value))


#: The name of the test without sigma.
NEIGHBOUR_TEST = "differences of geometric neighbours (nearest light/view pairs)"


#: Bit spreading of 10-bit integers for Z-order keys of 4 coordinates: bit ``b`` of ``v``
#: moved to bit ``4 b`` (a look-up instead of a loop over bits).
_SPREAD4 = np.zeros(1024, np.int64)
for _bit in range(10):
    _SPREAD4 |= ((np.arange(1024, dtype=np.int64) >> _bit) & 1) << (4 * _bit)
del _bit


def morton_keys(q):
    """Z-order (Morton) keys of integer coordinates ``q`` (..., 4), 10 bits each: bit ``b`` of
    coordinate ``d`` at bit ``4 b + d`` of the key."""
    return (_SPREAD4[q[..., 0]] | (_SPREAD4[q[..., 1]] << 1) | (_SPREAD4[q[..., 2]] << 2)
            | (_SPREAD4[q[..., 3]] << 3))


def grid_coordinates(x, shift, shifts, base=None):
    """The integer cells (10 bits) of the concatenated in-plane directions ``x`` (..., 4) on
    the ``shift``-th of ``shifts`` shifted grids (``base``: :func:`grid_base` of ``x``, when
    already computed)."""
    base = grid_base(x) if base is None else base
    return np.clip((base + shift * 23.0 / shifts).astype(np.int64), 0, 1023)


def grid_base(x):
    """The unshifted cell coordinates of ``x`` before rounding (:func:`grid_coordinates`)."""
    return (x + 1.0) * 0.5 * 1000.0 + 1.0


def geometric_pairs(wi, wo, shifts=4, window=3):
    """Disjoint pairs of rows close in geometry; returns ``(first, second)`` index arrays.

    Candidate neighbours are the rows within ``window`` places along Z-order (Morton)
    curves of ``(wi_x, wi_y, wo_x, wo_y)`` on ``shifts`` shifted grids (a shifted curve
    joins what a cell boundary of another splits); the candidate pairs are taken greedily,
    closest first (distance of the concatenated directions), while both rows are free.

    Any pairing fixed by the geometry alone is valid under independent noise (the test's
    distribution does not depend on it); close pairs give it power, since a misfit that is a
    smooth function of the geometry cancels in their differences. The row order of the
    table plays no part (a shuffled table gives the same pairs).
    """
    wi, wo = np.asarray(wi, np.float64), np.asarray(wo, np.float64)
    key = (wi.shape, hash(wi.tobytes()), hash(wo.tobytes()), shifts, window)
    if key in _PAIRS:  # a batch of tables on one geometry: paired once
        return _PAIRS[key]
    pairs = _pairs(wi, wo, shifts, window)
    for index in pairs:  # shared by every caller of the same geometry
        index.setflags(write=False)
    if len(_PAIRS) >= 8:
        _PAIRS.pop(next(iter(_PAIRS)))
    _PAIRS[key] = pairs
    return pairs


#: The last geometries paired (:func:`geometric_pairs`), by their bytes.
_PAIRS = {}


def _pairs(wi, wo, shifts, window):
    x = np.concatenate([wi[:, :2], wo[:, :2]], axis=1)
    n = len(x)
    firsts, seconds = [], []
    for k in range(shifts):
        order = np.lexsort((np.arange(n), morton_keys(grid_coordinates(x, k, shifts))))
        for off in range(1, window + 1):
            firsts.append(order[:-off])
            seconds.append(order[off:])
    i, j = np.concatenate(firsts), np.concatenate(seconds)
    i, j = np.minimum(i, j), np.maximum(i, j)  # a pair's orientation plays no part
    d = np.sum((wi[i] - wi[j]) ** 2 + (wo[i] - wo[j]) ** 2, axis=1)
    rank = np.argsort(d)
    a, b = rank[1:], rank[:-1]
    if np.any((d[a] == d[b]) & ((i[a] != i[b]) | (j[a] != j[b]))):
        rank = np.lexsort((j, i, d))  # exact ties between distinct pairs: broken by the rows
    return greedy_matching(i[rank], j[rank], n)


def greedy_matching(first, second, n):
    """The greedy matching of the candidate pairs ``(first[k], second[k])`` taken in order
    (a pair is kept when both rows are still free); returns ``(first, second)`` of the kept
    pairs in that order.

    Computed in rounds of locally dominant pairs (each the earliest remaining pair of both
    its rows, which the greedy pass keeps; Preis 1999): the same pairs as the sequential pass,
    with numpy work per round instead of a Python loop per candidate (10^5 rows: 1.2 million
    candidates).
    """
    first, second = np.asarray(first, np.int64), np.asarray(second, np.int64)
    order = np.flatnonzero(first != second)  # candidate positions still in play
    a, b = first[order], second[order]
    taken = []
    while len(order):
        earliest = np.full(n, len(first), np.int64)
        np.minimum.at(earliest, a, order)
        np.minimum.at(earliest, b, order)
        dominant = (earliest[a] == order) & (earliest[b] == order)
        taken.append(order[dominant])
        matched = np.zeros(n, bool)
        matched[a[dominant]] = True
        matched[b[dominant]] = True
        free = ~(matched[a] | matched[b])
        order, a, b = order[free], a[free], b[free]
    kept = np.sort(np.concatenate(taken)) if taken else np.zeros(0, np.int64)
    return first[kept], second[kept]


def distinct_rows(wi, wo, values):
    """Sorted indices of the first of each distinct row (directions and values).

    Rows are hashed to 64 bits (FNV-1a over their float64 words, ``-0.0`` as ``0.0``); only
    rows that share a hash are compared exactly (``np.unique`` over whole rows of a large
    table sorts 10^5 x 9 floats lexicographically: ~0.25 s, the hash ~10 ms).
    """
    rows = np.concatenate([np.asarray(wi, np.float64), np.asarray(wo, np.float64),
                           np.asarray(values, np.float64)], axis=1) + 0.0
    rows = np.ascontiguousarray(rows)
    words = rows.view(np.uint64)
    h = np.full(len(rows), 0xCBF29CE484222325, np.uint64)
    with np.errstate(over="ignore"):
        for k in range(words.shape[1]):
            h = (h ^ words[:, k]) * np.uint64(0x100000001B3)
    order = np.argsort(h, kind="stable")
    eq = h[order][1:] == h[order][:-1]
    if not eq.any():
        return np.arange(len(rows))
    collide = np.zeros(len(rows), bool)  # in sorted order: shares its hash with a neighbour
    collide[1:] |= eq
    collide[:-1] |= eq
    shared = np.sort(order[collide])
    _, exact = np.unique(rows[shared], axis=0, return_index=True)
    return np.sort(np.concatenate([order[~collide], shared[exact]]))


def duplicate_rows(wi, wo, values):
    """Rows that are exact copies of an earlier row (directions and values): ``(copies,
    unique)`` counts."""
    unique = len(distinct_rows(wi, wo, values))
    return len(np.asarray(values)) - unique, unique


def lack_of_fit(rss, n_res, dof, absolute, rows):
    """The lack-of-fit test (see the module docstring), or ``None``.

    ``rows`` (without sigma) has the fit's ``residuals`` and floor ``weights`` (N, C) and
    the rows' directions ``wi``, ``wo`` (N, 3); exact duplicate rows are tested once.
    """
    if absolute:
        if dof <= 0:
            return None
        chi2 = float(rss) * n_res
        reduced = chi2 / dof
        p = chi2_sf(chi2, dof)
        return dict(test="chi-square (sigma given)", statistic=chi2, reduced_chi2=reduced,
                    dof=float(dof), ratio=math.sqrt(reduced), p_value=p,
                    flag=flag(math.sqrt(reduced), p))
    if rows is None:
        return None
    r, w, wi, wo = rows.residuals, rows.weights, rows.wi, rows.wo
    if rows.values is not None:  # test each distinct row once (a copy is no new noise)
        keep = distinct_rows(wi, wo, rows.values)
        r, w, wi, wo = r[keep], w[keep], wi[keep], wo[keep]
    if r.shape[0] < 16:
        return None
    i, j = geometric_pairs(wi, wo)
    # A pair counts in a channel when both rows carry noise there (above the log floor).
    use = (w[i] > 0.5) & (w[j] > 0.5)
    m = int(use.sum())
    d2 = np.sum(np.where(use, (r[i] - r[j]) ** 2, 0.0))
    s2 = np.sum(np.where(use, (r[i] + r[j]) ** 2, 0.0))
    tested, *values = neighbour_test(d2, s2, m)
    return neighbour_dict(m, *values) if tested else None


def lack_text(lack):
    if "reduced_chi2" in lack:
        return (f"reduced chi-square {lack['reduced_chi2']:.3g} on {lack['dof']:.0f} degrees "
                f"of freedom (p = {lack['p_value']:.2g}): the residual RMS is "
                f"{lack['ratio']:.3g}x the given sigma")
    return (f"the residual RMS is {lack['ratio']:.3g}x the local noise estimated from "
            f"geometric neighbours ({lack['residual_rms']:.3g} vs {lack['noise_rms']:.3g}; "
            f"{lack['n_pairs']} pairs, p = {lack['p_value']:.2g}): the model does not "
            f"describe the data")
