"""The full chi-square matrix of the samplers and the harness's power checks (a measurement).

The suite (``tests/core/test_sampling.py``) runs a covering subset of 10 cases; this runs all 90
(every sampler x iso/aniso x alpha in {0.05, 0.3, 1} x theta_o in {20, 60, 85} degrees) at a
Sidak-corrected family-wise level of 0.01 over the 90, and three wrong pdfs that must be
rejected (the suite keeps one of them). Prints a markdown table; exit status 1 if a case fails.

Run from the repository root::

    PYTHONPATH=tests:tests/core python -m benchmarks.bench_chi2          # ~3-5 min on 2 cores
    PYTHONPATH=tests:tests/core python -m benchmarks.bench_chi2 --quick  # 10 cases, power checks
"""

from __future__ import annotations

import argparse
import sys

import jax

jax.config.update("jax_enable_x64", True)

import chi2  # noqa: E402
import test_sampling as ts  # noqa: E402
from microfit import sampling  # noqa: E402


def power_cases():
    """``(name, case, wrong pdf)``: each must be rejected."""
    wo60, wo20 = ts.view_direction(60.0), ts.view_direction(20.0)
    return [
        ("NDF pdf missing cos(theta_m)", (("ggx", "ndf"), False, 0.3, 60.0),
         ts.pdf_missing_cos(wo60, 0.3)),
        ("VNDF samples against the NDF-sampling pdf", (("ggx", "vndf"), False, 0.3, 60.0),
         lambda w: sampling.pdf_full(w, wo60, 0.3, sampling="ndf")),
        ("Beckmann VNDF pdf with alpha 5 % off", (("beckmann", "vndf"), True, 0.3, 20.0),
         lambda w: sampling.pdf_full(w, wo20, 0.315, 0.126, ndf="beckmann")),
    ]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the suite's 10 cases only")
    args = parser.parse_args(argv)
    cases = ts.CASES if args.quick else ts.ALL_CASES
    level = chi2.sidak(0.01, len(cases))
    print(f"| case | chi2 | dof | p | level {level:.3g} | integral of the pdf - 1 |")
    print("|---|---|---|---|---|---|")
    failed = 0
    for case in cases:
        r = ts.run_chi2(case, level=level)
        failed += not r.passed
        print(f"| {ts.case_id(case)} | {r.statistic:.1f} | {r.dof} | {r.p_value:.3g} | "
              f"{'pass' if r.passed else 'FAIL'} | {r.total_probability - 1:.2e} |", flush=True)
    print("\n| wrong pdf (must be rejected) | chi2 | p | rejected |\n|---|---|---|---|")
    for name, case, pdf in power_cases():
        r = ts.run_chi2(case, pdf=pdf, level=ts.LEVEL)
        failed += r.passed
        print(f"| {name} | {r.statistic:.1f} | {r.p_value:.3g} | "
              f"{'yes' if not r.passed else 'NO'} |", flush=True)
    print(f"\n{len(cases)} cases, {failed} failure(s)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
