"""Row counts as data: a table is prepared in chunks of ``CHUNK_ROWS`` rows, and one compiled
chunk program serves a table of any size (``prepare_chunks``, ``solve_chunks`` of
:mod:`microfit.fitting.internals`). Proven by sums and compile counts, never by
the clock.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import microfit
from microfit import cache
from microfit.cli.warmup import default_rows, synthetic_table
from microfit.fitting.internals import (CHUNK_ROWS, Limits, layout_for, normal_terms, prepare,
                                        prepare_chunks, prepare_stacked, solve, solve_chunks,
                                        solve_host, solve_pool, stacked_terms_at)
from microfit.solve.lackfit import distinct_rows, geometric_pairs, greedy_matching
from fit_cases import fit_quiet, gold_like_table

pytestmark = pytest.mark.precision("float64")

MODEL = microfit.Model()


_table = gold_like_table


@pytest.mark.parametrize("loss, sigma", [("log", False), ("relative", True)])
def test_the_chunks_normal_equations_sum_to_the_whole_tables(loss, sigma):
    """Summed over its chunks (the last one padded), ``J^T J``, ``J^T r`` and ``r^T r`` are
    the unchunked table's (1e-12 relative)."""
    table = _table(2 * CHUNK_ROWS + 37, 1, sigma=sigma)
    layout = layout_for(MODEL, {}, 3)
    whole = prepare(table, loss, {}, None, None, jnp.float64)
    chunks = prepare_chunks(table, loss, {}, None, None, jnp.float64)
    assert len(chunks.parts) == 3 and chunks.n_rows == table.n_samples
    assert {p.y[0].shape for p in chunks.parts} == {(CHUNK_ROWS,)}
    z = layout.pack({"alpha": 0.2, "f0": jnp.asarray([0.8, 0.5, 0.5])})
    expected = normal_terms(MODEL, layout, loss, z, whole)
    parts = [normal_terms(MODEL, layout, loss, z, p) for p in chunks.parts]
    for k, want in enumerate(expected):
        got = sum(np.asarray(p[k]) for p in parts)
        np.testing.assert_allclose(got, np.asarray(want), rtol=1e-12, atol=0)


def test_the_host_loop_over_chunks_is_the_device_loops_solve():
    """The same Levenberg-Marquardt rule on the host over three chunks and inside one program
    over the whole table: the same steps and result code, the same solution (1e-10)."""
    table = _table(2 * CHUNK_ROWS + 500, 2)
    layout = layout_for(MODEL, {}, 3)
    static = dict(model=MODEL, layout=layout, loss="log", step_tol=0.01, absolute=False)
    limits = Limits(np.float64(1e-8), np.float64(1e-10), np.int32(256), np.float64(1e-3))
    z0 = np.asarray(layout.pack({"alpha": 0.4, "f0": jnp.asarray([0.5, 0.5, 0.5])}))
    whole = prepare(table, "log", {}, None, None, jnp.float64, pad=True)
    one = cache.call(solve, dict(static, solver="lm", max_steps=None), limits, z0, whole)
    two = solve_chunks(limits, z0, prepare_chunks(table, "log", {}, None, None, jnp.float64),
                       **static)
    assert int(one.steps) == int(two.steps) > 3 and int(one.code) == int(two.code) == 0
    for field in ("z", "jtj", "rss", "dpdz"):
        np.testing.assert_allclose(np.asarray(getattr(two, field)),
                                   np.asarray(getattr(one, field)), rtol=1e-10, atol=1e-300)


def test_a_pool_of_lanes_is_independent_solves_with_one_rule():
    """``solve_pool`` (fit_batch's loop) over 7 tables in 3 lanes, lanes refilled as their
    tables stop, is ``solve_host`` (fit's loop) on each table alone: the same steps, result
    code, and solution (1e-12); the starts differ, so the tables stop at different passes."""
    tables = [_table(300, seed) for seed in range(7)]
    layout = layout_for(MODEL, {}, 3)
    limits = Limits(np.float64(1e-8), np.float64(1e-10), np.int32(256), np.float64(1e-3))
    stacked = prepare_stacked(tables, "log", {}, None, None, jnp.float64, pad=True)
    z0 = np.stack([np.asarray(layout.pack({"alpha": a, "f0": jnp.asarray([0.5, 0.5, 0.5])}))
                   for a in (0.05, 0.1, 0.2, 0.3, 0.4, 0.6, 0.8)])
    static = dict(model=MODEL, layout=layout, loss="log")

    seen = []

    def at(z, k):  # table k's normal equations at z
        out = stacked_terms_at(np.repeat(z[None], 7, axis=0), stacked, width=7, **static)
        return out.jtj[k], out.g[k], out.rss[k]

    def pool_terms(z, lanes):
        seen.append(lanes.copy())
        return tuple(np.stack(x) for x in zip(*(at(zi, k) for zi, k in zip(z, lanes))))

    rule = dict(n_res=stacked.n_res, bounded=layout.bounded, absolute=False, step_tol=0.01)
    pool = solve_pool(limits, z0, pool_terms, width=3, **rule)
    assert len({int(s) for s in pool.steps}) > 1 and len(seen) < int(np.sum(pool.steps + 1))
    for k in range(7):
        alone = solve_host(limits, z0[k], lambda z, k=k: at(z, k),
                           **dict(rule, n_res=float(stacked.n_res)))
        assert int(pool.steps[k]) == int(alone.steps) and int(pool.code[k]) == int(alone.code) == 0
        np.testing.assert_allclose(pool.z[k], alone.z, rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(pool.rss[k], alone.rss, rtol=1e-12)


def test_after_the_warmups_table_no_row_count_compiles_anything():
    """One fit of ``microfit warmup``'s default table, then tables of 100 to 9,001 rows (one
    chunk, the coarse-to-fine stages, several chunks, the whole table from the start): no
    program is compiled, and every fit converges."""
    (rows,) = default_rows()
    fit_quiet(synthetic_table(MODEL, rows), MODEL)
    before = cache.COMPILE_STATS["count"]
    for n, options in [(100, {}), (1999, {}), (2049, {}), (5000, {}), (9001, {}),
                       (4100, {"coarse": None})]:
        result, _ = fit_quiet(_table(n, n), MODEL, **options)
        assert result.converged, (n, result.diagnostics["message"])
        assert result.diagnostics["n_samples"] == n
    assert cache.COMPILE_STATS["count"] == before


def _sequential(first, second, n):
    free = np.ones(n, bool)
    out = []
    for a, b in zip(first.tolist(), second.tolist()):
        if a != b and free[a] and free[b]:
            free[a] = free[b] = False
            out.append((a, b))
    return out


@pytest.mark.parametrize("n, m", [(2, 3), (40, 300), (2000, 30000)])
def test_the_matching_in_rounds_is_the_sequential_greedy_one(n, m):
    """Rounds of locally dominant pairs keep exactly the pairs of the one-by-one greedy pass
    (repeated rows, self pairs and duplicate candidates included)."""
    rng = np.random.default_rng(n)
    first, second = rng.integers(0, n, m), rng.integers(0, n, m)
    got = greedy_matching(first, second, n)
    assert list(zip(got[0].tolist(), got[1].tolist())) == _sequential(first, second, n)


def test_geometric_pairs_are_disjoint_and_close():
    """Every row in at most one pair; pairs much closer than random rows."""
    rng = np.random.default_rng(5)
    wi, wo = (microfit.frames.uniform_hemisphere(4000, rng) for _ in range(2))
    i, j = geometric_pairs(wi, wo)
    assert len(np.unique(np.concatenate([i, j]))) == 2 * len(i) > 0.8 * 4000
    d = np.sum((wi[i] - wi[j]) ** 2 + (wo[i] - wo[j]) ** 2, axis=1)
    d_random = np.sum((wi[i] - wi[::-1][i]) ** 2 + (wo[i] - wo[::-1][i]) ** 2, axis=1)
    assert np.median(d) < 0.05 * np.median(d_random)


def test_distinct_rows_by_hash_are_numpys_unique_rows():
    """Hashing rows finds exactly the rows ``np.unique(axis=0)`` keeps: planted copies (rows
    sharing a hash are compared exactly), a ``-0.0`` against ``0.0``, runs of copies."""
    rng = np.random.default_rng(3)
    n = 3000
    wi, wo, v = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.uniform(size=(n, 3))
    src, dst = rng.integers(0, n, 300), rng.integers(0, n, 300)
    wi[dst], wo[dst], v[dst] = wi[src], wo[src], v[src]
    wi[0, 0] = 0.0
    wi[1], wo[1], v[1] = wi[0], wo[0], v[0]
    wi[1, 0] = -0.0
    _, expected = np.unique(np.concatenate([wi, wo, v], axis=1), axis=0, return_index=True)
    np.testing.assert_array_equal(distinct_rows(wi, wo, v), np.sort(expected))
    few = np.repeat(rng.normal(size=(4, 3)), 5, axis=0)  # 20 rows, 4 distinct
    assert len(distinct_rows(few, few, few)) == 4
