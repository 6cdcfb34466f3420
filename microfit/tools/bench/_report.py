"""The outputs of ``microfit bench``: CSV rows, JSON, the Markdown report, the plot."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from microfit.errors import printable
from microfit.io.atomic import atomic_write, check_target

from ._matrix import DEFAULT, NOISE_SIGMA, config_label
from ._pareto import TIE, pareto_plot, problem_key

__all__ = ["CSV_FIELDS", "rows_csv", "format_markdown", "plot_groups", "output_paths",
           "check_outputs", "write_outputs", "jsonable"]

CSV_FIELDS = ("label", "solver", "dtype", "n", "loss", "model", "starts", "coarse", "method",
              "seeds",
              "compile_s", "cold_s", "wall_s", "wall_min_s", "rel_err", "rel_err_max",
              "err_se", "err_se_max", "residual_rms", "steps", "converged", "pareto", "error")


def rows_csv(rows):
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, "") for k in CSV_FIELDS})
    return buf.getvalue()


def _table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _g(x, fmt=".3g"):
    if x is None or x == "":
        return "-"
    return format(x, fmt)


def format_markdown(out, command=None, plot_name=None):
    """The report as Markdown; ``plot_name``: the Pareto plot's file, linked when given."""
    lines = ["# microfit bench", ""]
    if command:
        lines += [f"Command: `{command}` (wall time {out['wall_s']:.0f} s; jax {out['jax']}, "
                  f"python {out['python']}, {out['machine']}).", ""]
    lines += [f"Each row: compile once, then {out['seeds']} seeds, each the median of "
              f"{out.get('repeats', 1)} timed fits; medians over the seeds. Parameter error: max "
              "over the free entries of |p - t| / |t| (rotation: / pi); in SE: max |p - t| / "
              f"stderr. Tables: the model on uniform random pairs, log-normal noise sigma = "
              f"{NOISE_SIGMA}. Default: {config_label(DEFAULT)} = "
              + ", ".join(f"{k}={v}" for k, v in DEFAULT.items()) + ".", ""]
    if plot_name:
        lines += [f"![Pareto plot]({plot_name})", ""]
    if out["notes"]:
        lines += ["Notes: " + "; ".join(out["notes"]), ""]
    rows = out["rows"]
    default = [r for r in rows if r["label"] == "default" and not r.get("error")]
    if default:
        peers = [r["label"] for r in rows if problem_key(r) == problem_key(default[0])
                 and r is not default[0] and not r.get("error")]
        lines += [f"The default is {'on' if default[0].get('pareto') else '**not** on'} the "
                  f"Pareto front of its problem (model {DEFAULT['model']}, N = {DEFAULT['n']}; "
                  f"compared with: {', '.join(peers)}).", ""]
    lines.append(_table(
        ["configuration", "wall (ms)", "compile (s)", "rel. error", "max rel. error",
         "error (SE)", "residual RMS", "steps", "converged",
         f"Pareto (same model and N; ties within {TIE:.0%})"],
        [[r["label"], _g(r.get("wall_s", 0) * 1e3, ".1f") if not r.get("error") else "-",
          _g(r.get("compile_s"), ".1f"), _g(r.get("rel_err")), _g(r.get("rel_err_max")),
          _g(r.get("err_se"), ".2f"), _g(r.get("residual_rms"), ".4g"), _g(r.get("steps"), ".0f"),
          r.get("converged", "-"), "yes" if r.get("pareto") else (r.get("error") or "")]
         for r in rows]))
    lines.append("")
    if "skip" in out:
        s = out["skip"]
        has_fit = "fit_ms" in s[0]
        lines += ["## Skip what a scene doesn't need", "",
                  "Eval: jitted `Model.eval` on N pairs, median of interleaved repeats; "
                  "ratio to the baseline. Fit: `microfit.fit` defaults, median of seeds, "
                  "compile excluded; compilations = COMPILE_STATS count of the first fit.", ""]
        head = ["case", "eval (ms)", "eval ratio"]
        if has_fit:
            head += ["free entries", "fit (ms)", "fit ratio", "fit compile (s)", "compilations"]
        body = []
        for r in s:
            line = [r["case"], _g(r["eval_ms"], ".2f"), _g(r["eval_ratio"], ".2f")]
            if has_fit:
                line += [r["n_free"], _g(r["fit_ms"], ".1f"), _g(r["fit_ratio"], ".2f"),
                         _g(r["fit_compile_s"], ".1f"), r["fit_compiles"]]
            body.append(line)
        lines += [_table(head, body), "", "### Compilations of repeated fits", ""]
        lines += [_table(["fit", "N", "compilations", "compile (s)", "wall (s)"],
                         [[c["fit"], c["n"], c["compilations"], _g(c["compile_s"], ".2f"),
                           _g(c["wall_s"], ".2f")] for c in out["compile"]]), ""]
    if "imports" in out:
        lines += ["## Import and start-up", "",
                  "Fresh subprocess per path; in-process time of the statement, and the whole "
                  "process (interpreter start included).", "",
                  _table(["path", "statement (s)", "process (s)", "optional packages imported"],
                         [[r["path"], _g(r["in_process_s"], ".2f"), _g(r["process_s"], ".2f"),
                           r["optional_imported"] + (f" ({r['error']})" if r["error"] else "")]
                          for r in out["imports"]]), ""]
    return "\n".join(lines)


def plot_groups(rows):
    """Plot panels: solvers/initialisation at the default N, and the sample-count sweep."""
    by_n = [i for i, r in enumerate(rows) if not r.get("error")
            and all(r.get(k) == DEFAULT[k] for k in ("loss", "model"))]
    at_default = [i for i in by_n if rows[i]["n"] == DEFAULT["n"]]
    groups = [("all rows", list(range(len(rows))))]
    if len(set(rows[i]["n"] for i in by_n)) > 1:
        groups.append(("log loss, iso model: sample counts", by_n))
    if 1 < len(at_default) < len(rows):
        groups.append((f"N = {DEFAULT['n']}", at_default))
    return groups


def output_paths(out_dir):
    """The four output files in ``out_dir``: ``{"csv", "json", "md", "png"} -> Path``."""
    out_dir = Path(out_dir)
    paths = {k: out_dir / f"bench.{k}" for k in ("csv", "json", "md")}
    paths["png"] = out_dir / "bench_pareto.png"
    return paths


def check_outputs(out_dir, force=False):
    """Raise what :func:`write_outputs` would raise for its files, writing nothing."""
    if not Path(out_dir).is_dir():
        raise FileNotFoundError(f"{printable(out_dir)}: no such folder (create it first)")
    for p in output_paths(out_dir).values():
        check_target(p, force=force)


def write_outputs(out, out_dir, command=None, force=False):
    """Write ``bench.csv``, ``bench.json``, ``bench_pareto.png`` and ``bench.md`` into
    ``out_dir`` (an existing folder), each atomically; all are checked before the first."""
    check_outputs(out_dir, force)
    paths = output_paths(out_dir)
    atomic_write(paths["csv"], rows_csv(out["rows"]), force=force)
    atomic_write(paths["json"], json.dumps(out, indent=1, default=jsonable) + "\n", force=force)
    png = io.BytesIO()
    pareto_plot(out["rows"], png, plot_groups(out["rows"]))
    atomic_write(paths["png"], png.getvalue(), force=force)
    atomic_write(paths["md"], format_markdown(out, command, paths["png"].name), force=force)
    return paths


def jsonable(obj):
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)
