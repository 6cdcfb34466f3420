"""Programs that depend on the configuration only: padded row buckets, compile counts.

A table is padded to a row bucket with zero-weight copies of its first row
(:func:`microfit.fitting.internals.prepare` with ``pad=True``): every sum over the rows is the
one of the unpadded table, so the answer is the same, and a table of another row count in
the same bucket runs the programs already compiled (counted, never timed).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import microfit
from microfit import cache as _compile
from microfit.fitting.internals import (MIN_BUCKET, Limits, bucket_size, layout_for,
                                        normal_terms, prepare, solve)
from fit_cases import fit_quiet, gold_like_table

pytestmark = pytest.mark.precision("float64")

MODEL = microfit.Model()


_table = gold_like_table


def test_bucket_sizes():
    """Buckets hold the table, waste at most a third of their rows, and are few."""
    sizes = [bucket_size(n) for n in range(1, 20000)]
    assert all(s >= n for n, s in zip(range(1, 20000), sizes))
    assert all(s <= max(MIN_BUCKET, 1.5 * n) for n, s in zip(range(1, 20000), sizes))
    assert len(set(sizes)) <= 20
    assert bucket_size(1000) == bucket_size(1001) == 1024


@pytest.mark.parametrize("loss, sigma, weight", [("log", False, False),
                                                 ("cosine", False, True),
                                                 ("relative", True, False)])
def test_padding_gives_the_same_answer(loss, sigma, weight):
    """Normal equations and a whole LM solve on the padded problem equal the unpadded ones
    (to 1e-12 relative)."""
    table = _table(700, 1, sigma=sigma, weight=weight)
    layout = layout_for(MODEL, {}, 3)
    plain = prepare(table, loss, {}, None, None, jnp.float64)
    padded = prepare(table, loss, {}, None, None, jnp.float64, pad=True)
    assert padded.y[0].shape == (bucket_size(700),) and plain.y[0].shape == (700,)
    z = layout.pack({"alpha": 0.2, "f0": jnp.asarray([0.8, 0.5, 0.5])})
    for a, b in zip(normal_terms(MODEL, layout, loss, z, plain),
                    normal_terms(MODEL, layout, loss, z, padded)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-12, atol=0)
    static = dict(model=MODEL, layout=layout, loss=loss, solver="lm", step_tol=0.01,
                  absolute=sigma)
    limits = Limits(np.float64(1e-8), np.float64(1e-10), np.int32(256), np.float64(1e-3))
    one, two = (_compile.call(solve, static, limits, z, p) for p in (plain, padded))
    assert int(one.steps) == int(two.steps) and int(one.code) == int(two.code) == 0
    for field in ("z", "jtj", "rss", "dpdz"):
        np.testing.assert_allclose(np.asarray(getattr(two, field)),
                                   np.asarray(getattr(one, field)), rtol=1e-12, atol=1e-300)
    # The gradient vanishes at the solution: compared on the scale of its terms.
    scale = float(np.sqrt(np.max(np.diag(np.asarray(one.jtj))) * float(one.rss)))
    np.testing.assert_allclose(np.asarray(two.g), np.asarray(one.g), rtol=0,
                               atol=1e-12 * scale)


def test_a_new_row_count_in_the_same_bucket_compiles_nothing():
    """One compile set per configuration and bucket: a table of another row count in the
    same bucket (300 and 350 rows: bucket 384) adds no compilation, multi-start included."""
    fit_quiet(_table(300, 2), MODEL)
    before = _compile.COMPILE_STATS["count"]
    result, _ = fit_quiet(_table(350, 3), MODEL)
    assert _compile.COMPILE_STATS["count"] == before
    assert result.converged and result.diagnostics["n_samples"] == 350
    assert len(result.diagnostics["starts"]) >= 1
    # The answer is the table's own: 350 rows enter the covariance, not 384.
    assert result.diagnostics["objective"] > 0


def test_one_solve_program_for_every_step_cap_and_damping():
    """The probe, the chunks and the nearly undamped refine of ``"lm"`` run one compiled
    solve: its step cap and damping are arrays."""
    table = _table(300, 4)
    fit_quiet(table, MODEL, starts=3)
    before = _compile.COMPILE_STATS["count"]
    fit_quiet(table, MODEL, starts=1, max_steps=7)
    fit_quiet(table, MODEL, starts=2, rtol=1e-6)
    assert _compile.COMPILE_STATS["count"] == before


def test_import_of_the_solver_package_stays_light():
    """Choosing ``"lm"`` never loads optimistix (fresh interpreter)."""
    import subprocess
    import sys

    code = ("import sys, numpy as np, microfit\n"
            "from microfit.frames import uniform_hemisphere\n"
            "rng = np.random.default_rng(0)\n"
            "wi = uniform_hemisphere(200, rng, min_elevation_deg=3.0)\n"
            "wo = uniform_hemisphere(200, rng, min_elevation_deg=3.0)\n"
            "m = microfit.Model()\n"
            "y = np.asarray(m.eval(m.params(alpha=0.2, f0=0.5), wi, wo))\n"
            "microfit.fit(microfit.MeasurementTable.from_arrays(wi, wo, y), m)\n"
            "print(any(k.split('.')[0] in ('optimistix', 'lineax') for k in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip().splitlines()[-1] == "False"
