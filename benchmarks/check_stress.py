"""Check ``microfit stress``'s whole quick grid (or the full one): every section covered, every
count zero (moved from ``tests/core/test_stress.py``, [house] issue 23).

The test suite runs every section of the grid on its smallest cases (one eval configuration,
one sampler); this check runs all of them, the grid ``microfit stress --quick`` runs (2 eval
configurations, 2 samplers, the albedo table, 9 fits; ~2 min on 2 cores), and asserts what
the suite asserted of it before: derivatives of every kind counted, every count checked
non-zero, no notes, at least 9 fits over the four geometries and a 10-sample table; then zero
NaN/Inf (the Beckmann VNDF sampler's included), zero false convergence, no fit that raised,
zero other failures. Prints one line per check; exit status 1 when any fails.

Usage: ``python -m benchmarks.check_stress [--full] [--seed 0]``
"""

from __future__ import annotations

import argparse
import sys

#: The geometries of the fit section's tables.
GEOMETRIES = {"random", "in-plane", "backscatter", "single-incidence"}
#: Failure keys that count something other than a non-finite value.
NOT_NAN_INF = ("wrong", "below horizon", "< 0", "!=", "outside", "raised")


def checks(report, min_fits=9):
    """``{check: ok}`` of a :func:`microfit.tools.stress.run_stress` report over every section."""
    checked, failed = report["checked"], report["failed"]
    nan_inf = [k for k, v in failed.items() if v and not any(t in k for t in NOT_NAN_INF)]
    fits = report["fits"]
    return {
        "eval: forward derivatives counted": any(k.startswith("eval ") and "jacfwd" in k
                                                 for k in checked),
        "eval: reverse derivatives counted": any(k.startswith("eval ") and "grad[" in k
                                                 for k in checked),
        "sampling: derivatives counted": any(k.startswith("sample ") and "jacfwd" in k
                                             for k in checked),
        "LUT: d/dalpha counted": any(k.startswith("LUT ") and "/dalpha" in k for k in checked),
        "no notes": report["notes"] == [],
        "every count checked something": all(v > 0 for v in checked.values()),
        f"at least {min_fits} fits": len(fits) >= min_fits,
        "fits over every geometry": {r["geometry"] for r in fits} >= GEOMETRIES,
        "a 10-sample fit": any(r["n"] == 10 for r in fits),
        "no NaN/Inf": not [k for k in nan_inf if not k.startswith("sample beckmann")],
        "no NaN/Inf in the Beckmann sampler": not [k for k in nan_inf
                                                   if k.startswith("sample beckmann")],
        "no false convergence": report["false_converged"] == 0,
        "no fit raised": not [r for r in fits if "error" in r],
        "no other failures": report["other_failures"] == 0,
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--full", action="store_true", help="the full grid (~2.5 min idle)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the fit tables")
    args = parser.parse_args(argv)
    from microfit.tools import stress

    report = stress.run_stress(quick=not args.full, seed=args.seed)
    results = checks(report)
    for name, ok in results.items():
        print(f"{name}: {'ok' if ok else 'FAILED'}")
    print(f"{'full' if args.full else 'quick'} grid, {sum(report['checked'].values()):,} "
          f"entries, {len(report['fits'])} fits, {report['wall_s']:.0f} s")
    return 0 if all(results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
