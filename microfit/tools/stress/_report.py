"""The stress report as Markdown (and the JSON encoder of its numpy values)."""

from __future__ import annotations

import json

import numpy as np

from ._grid import ABS_FLOOR, BOUND_TOL, FALSE_SE, NOISE_SIGMA, SCALED_FLOOR

__all__ = ["format_report", "jsonable"]


def _fmt(x):
    if isinstance(x, float):
        return f"{x:.3g}"
    return str(x)


def format_report(report, command=None):
    """The report as Markdown."""
    lines = ["# microfit stress report", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    lines += [
        f"{'quick' if report['quick'] else 'full'} grid; jax {report['jax']}, python "
        f"{report['python']}; wall time {report['wall_s']:.1f} s ("
        + ", ".join(f"{k} {v:.1f} s" for k, v in report["timings_s"].items()) + ").",
        "",
        "## Summary",
        "",
        "| count | value |",
        "|---|---|",
        f"| NaN/Inf entries (values, jacfwd, grad, samples, pdfs, LUT, fitted parameters) "
        f"| **{report['nan_inf']}** |",
        f"| fits with converged=True but wrong | **{report['false_converged']}** |",
        f"| other failures (value below horizon != 0, negative, |wi| != 1, E outside [0,1], "
        f"fit raised) | **{report['other_failures']}** |",
        f"| fits honestly reporting converged=False | {report['honest_nonconverged']} |",
        f"| worst relative error float32 vs float64 (values/pdfs, scaled) | "
        f"{report['worst_rel_f32']:.3g} |",
        f"| checked entries | {sum(report['checked'].values()):,} |",
        "",
        f"Bar (zero NaN/Inf, zero false convergence, zero other failures): "
        f"**{'PASSED' if report['passed'] else 'FAILED'}**.",
        "",
    ]
    if report["notes"]:
        lines += ["Notes: " + "; ".join(report["notes"]), ""]
    lines += ["## Checks", "", "| check | entries | failed |", "|---|---:|---:|"]
    for k in report["checked"]:
        lines.append(f"| {k} | {report['checked'][k]:,} | {report['failed'][k]} |")
    lines.append("")
    if report["examples"]:
        lines += ["## Reproductions (first failure of each check)", ""]
        for k, ex in report["examples"].items():
            lines.append(f"- **{k}**: `{json.dumps(ex, default=str)}`")
        lines.append("")
    lines += ["## float32 against float64", "",
              "Reference: float64 on the float32-rounded inputs. `jacfwd` errors are relative "
              "to the largest derivative of the same parameter set, over the sets with every "
              "alpha >= 1e-4 (below it alpha is clamped).", "",
              f"*scaled*: entries at least {SCALED_FLOOR:g} of their parameter set's peak; "
              "*raw*: every entry above 1e-30 (dominated by values negligible beside the "
              "peak, e.g. the multiple-scattering lobe at alpha = 0).", "",
              "| check | points | worst rel. error (scaled) | worst rel. error (raw) | "
              "worst rel. jacfwd error | f32 underflows | worst (scaled) at |",
              "|---|---:|---:|---:|---:|---:|---|"]
    for r in report["float32_vs_float64"]:
        lines.append(f"| {r['check']} | {r['points']:,} | {r['worst_rel_value']:.3g} | "
                     f"{r['worst_rel_raw']:.3g} | "
                     f"{_fmt(r.get('worst_rel_jacfwd_scaled', '-'))} | {r['underflow_f32']} | "
                     f"`{json.dumps(r['worst_at'], default=jsonable)}` |")
    lines += ["", "## Fits", "",
              f"Tables: the model itself in float64 on the geometry, log-normal noise sigma = "
              f"{NOISE_SIGMA}; loss log unless stated. *Wrong* = a free parameter beyond "
              f"{FALSE_SE:g} standard errors (and {ABS_FLOOR:g} absolute), a non-finite "
              f"standard error, a bound value {BOUND_TOL:g} from the truth, or chi2/dof above "
              "its 1 - 1e-6 quantile.", "",
              "| case | model | geometry | N | converged | wrong | worst error (SE) | "
              "chi2/dof | steps | time (s) | message / reasons |",
              "|---|---|---|---:|---|---|---:|---:|---:|---:|---|"]
    for r in report["fits"]:
        if "error" in r:
            lines.append(f"| {r['case']} | {r['model']} | {r['geometry']} | {r['n']} | raised | "
                         f"- | - | - | - | - | {r['error']} |")
            continue
        why = r["message"] + ("; " + "; ".join(r["reasons"]) if r["reasons"] else "")
        lines.append(
            f"| {r['case']} | {r['model']} | {r['geometry']} | {r['n']} | {r['converged']} | "
            f"{'**yes**' if r['wrong'] and r['converged'] else ('yes' if r['wrong'] else 'no')} | "
            f"{r['worst_err_se']:.2f} | {r['chi2_dof']:.3f} | {r['steps']} | {r['wall_s']:.2f} | "
            f"{why} |")
    lines.append("")
    return "\n".join(lines)


def jsonable(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return str(obj)
