"""Noise-free recovery over the whole pairwise covering array of model options (a measurement).

``tests/fitting/test_recovery.py`` fits 4 of the 13 rows of its covering array (every option value
at least once); this fits all 13 (every pair of option values) and prints, per configuration,
whether the fit converged, the worst parameter error (relative; rotation absolute) and the
wall time of the first fit (compile included) and of a second one. Exit status 1 if a row
misses ``REL_TOL``.

Run from the repository root::

    PYTHONPATH=tests:tests/fitting python -m benchmarks.bench_recovery  # ~2-3 min, 2 quiet cores
"""

from __future__ import annotations

import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import test_recovery as tr  # noqa: E402
from fit_cases import fit_quiet  # noqa: E402


def main():
    print("| configuration | converged | worst error | first fit (s) | second fit (s) |")
    print("|---|---|---|---|---|")
    failed = 0
    for config in tr.CONFIGS:
        model, truth = tr.truth_of(config)
        table = tr.noise_free_table(model, truth)
        t0 = time.perf_counter()
        result, _ = fit_quiet(table, model, starts=1, coarse=None)
        t1 = time.perf_counter()
        fit_quiet(table, model, starts=1, coarse=None)
        t2 = time.perf_counter()
        worst = max(tr.recovery_errors(result, truth).values())
        ok = result.converged and worst < tr.REL_TOL
        failed += not ok
        print(f"| {tr.config_id(config)} | {result.converged} | {worst:.2e} | {t1 - t0:.1f} | "
              f"{t2 - t1:.3f} |", flush=True)
    print(f"\n{len(tr.CONFIGS)} configurations, {failed} failure(s) (tolerance {tr.REL_TOL:g})")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
