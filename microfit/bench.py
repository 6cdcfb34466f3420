"""Run time against error, and "skip what a scene doesn't need": ``microfit bench``.

The fit matrix
--------------
One-factor-at-a-time around the default configuration (``lm``, float64, log loss,
isotropic GGX with RGB Schlick F0, ``starts=3``, ``coarse=2000``): each row changes one
factor, solver (lm, optimistix-lm, gauss-newton, dogleg, bfgs), dtype (float32, float64),
sample count (10^3 ... 10^6), loss (log, relative, cosine, robust), model (anisotropic,
diffuse, multiscatter), initialisation (``starts=1`` against the default multi-start),
coarse-to-fine (``coarse=None`` against the default) and least squares against the
posterior (``method="posterior"``: the fit, then ``POSTERIOR_STEPS`` emcee steps of 32
walkers; its parameters are the posterior medians, its errors in units of the posterior
standard deviation, its wall time includes the fit; timed once per seed). Each
configuration is fitted once to
compile (its ``diagnostics["compile_time_s"]`` is the compile time), then on ``seeds``
fresh synthetic tables (the model itself in float64 on uniform random direction pairs,
log-normal noise of ``NOISE_SIGMA``); the row records the median wall time, the parameter
error against the truth (max over the free entries of ``|p - t| / |t|``, and of
``|p - t| / stderr``), the residual RMS and how many fits converged.

The skip table
--------------
Eval cost (``Model.eval``, jitted, median of interleaved repeats) and fit cost of: iso vs
aniso, diffuse off/on, multiscatter off/on, free vs fixed F0, monochrome vs RGB; compile
counts of repeated fits (:data:`microfit.fitting._compile.COMPILE_STATS`); ``import microfit`` and
CLI start-up time, and which optional packages (emcee, OpenEXR, matplotlib, colour) each
path imports (a fresh subprocess per path, ``sys.modules``).

A baseline (e.g. scipy on a plain-numpy model, ``benchmarks/numpy_model.py``) can be put on
the plot through ``--baseline FILE.py:FUNCTION``; the product never imports ``benchmarks/``.
``FUNCTION(table, truth) -> {"label": str, "params": {name: value}, "wall_s": float}`` is
called once per seed on the same tables (after one warm-up call).

Outputs: ``bench.csv``, ``bench.json``, ``bench_pareto.png`` (matplotlib, Agg, imported only
here) and ``bench.md`` in ``--out-dir``. The machine may be shared: compare rows of one run
(medians, ratios), not absolute times across runs.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import platform
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

__all__ = ["run_bench", "default_matrix", "quick_matrix", "main", "add_arguments",
           "pareto_front", "skip_table", "import_table"]

NOISE_SIGMA = 0.01
RGB = [0.95, 0.64, 0.54]
DEFAULT = dict(solver="lm", dtype="float64", n=10_000, loss="log", model="iso", starts=3,
               coarse=2000, method="lsq")
MODELS = {
    "iso": (dict(), dict(alpha=0.1225, f0=RGB)),
    "aniso": (dict(anisotropic=True),
              dict(alpha_x=0.36, alpha_y=0.0625, rotation=math.radians(30.0), f0=RGB)),
    "diffuse": (dict(diffuse=True), dict(alpha=0.36, f0=[0.04] * 3,
                                         diffuse_albedo=[0.05, 0.2, 0.5])),
    "multiscatter": (dict(multiscatter=True), dict(alpha=0.36, f0=RGB)),
    "mono": (dict(), dict(alpha=0.1225, f0=[0.64])),
}
OPTIONAL_PACKAGES = ("emcee", "OpenEXR", "matplotlib", "colour")


def _cfg(**changes):
    c = dict(DEFAULT)
    c.update(changes)
    return c


def default_matrix(max_n=1_000_000):
    """The full one-factor-at-a-time matrix (see the module docstring)."""
    rows = [_cfg()]
    rows += [_cfg(solver=s) for s in ("optimistix-lm", "gauss-newton", "dogleg", "bfgs")]
    rows += [_cfg(dtype="float32")]
    for n in (1_000, 100_000, 1_000_000):
        if n <= max_n:
            rows += [_cfg(n=n), _cfg(n=n, coarse=None)]
    rows += [_cfg(n=100_000, dtype="float32")] if max_n >= 100_000 else []
    rows += [_cfg(loss=loss) for loss in ("relative", "cosine", "robust")]
    rows += [_cfg(model=m) for m in ("aniso", "diffuse", "multiscatter")]
    rows += [_cfg(starts=1), _cfg(coarse=None)]
    rows += [_cfg(method="posterior"), _cfg(method="posterior", dtype="float32")]
    return _dedupe(rows)


def quick_matrix():
    """About a minute: the default, a second solver, single start, coarse-to-fine off."""
    base = dict(n=2_000, coarse=500)
    return _dedupe([_cfg(**base), _cfg(**dict(base, solver="gauss-newton")),
                    _cfg(**dict(base, starts=1)), _cfg(**dict(base, coarse=None))])


def _dedupe(rows):
    out, seen = [], set()
    for r in rows:
        key = tuple(sorted(r.items(), key=lambda kv: kv[0]))
        if key not in seen:
            seen.add(key)
            out.append(r)
    return out


def config_label(c):
    parts = []
    for k in ("solver", "dtype", "n", "loss", "model", "starts", "coarse", "method"):
        if c.get(k, DEFAULT[k]) != DEFAULT[k]:
            parts.append(f"{k}={c.get(k)}")
    return ", ".join(parts) or "default"


# ---------------------------------------------------------------------- data
def _model(name):
    from .model import Model

    return Model(**MODELS[name][0])


def make_table(model_name, n, seed):
    """``(MeasurementTable, truth)``: the model in float64 on random pairs, log-normal noise."""
    import jax

    from .data import MeasurementTable

    model = _model(model_name)
    truth = dict(MODELS[model_name][1])
    rng = np.random.default_rng(seed)
    from .stress import uniform_hemisphere

    def hemi(k):
        return uniform_hemisphere(k, rng)

    wi, wo = hemi(n), hemi(n)
    with jax.enable_x64(True):
        f = np.asarray(model.eval(model.params(**truth, dtype=jax.numpy.float64), wi, wo))
    y = f * np.exp(NOISE_SIGMA * rng.standard_normal(f.shape))
    return MeasurementTable.from_arrays(wi, wo, y), truth


def param_errors(result, model, truth):
    """``(max relative error, max error in standard errors)`` over the free entries."""
    from .stress import _canonical

    t = _canonical(model, truth)
    se = np.sqrt(np.clip(np.diag(result.covariance), 0, None))
    rel, in_se = 0.0, 0.0
    for i, label in enumerate(result.covariance_names):
        name, _, idx = label.partition("[")
        v = np.atleast_1d(result.params[name])[int(idx[:-1]) if idx else 0]
        tv = np.atleast_1d(t[name])
        tv = float(tv[min(int(idx[:-1]) if idx else 0, tv.size - 1)])
        err = abs(float(v) - tv)
        if name == "rotation":
            err = abs((float(v) - tv + math.pi / 2) % math.pi - math.pi / 2)
            rel = max(rel, err / math.pi)
        else:
            rel = max(rel, err / max(abs(tv), 1e-12))
        if np.isfinite(se[i]) and se[i] > 0:
            in_se = max(in_se, err / se[i])
    return rel, in_se


# ---------------------------------------------------------------------- the matrix
#: emcee steps (32 walkers) of a ``method="posterior"`` row; its parameters are the
#: posterior medians, its standard errors the posterior standard deviations.
POSTERIOR_STEPS = 1000


class _PosteriorRow:
    """A posterior seen through the attributes the bench reads from a FitResult."""

    def __init__(self, lsq_result, post):
        self.covariance_names = lsq_result.covariance_names
        self.params = dict(lsq_result.params)
        sd = []
        for label in self.covariance_names:
            name, _, idx = label.partition("[")
            k = int(idx[:-1]) if idx else 0
            stats = post.summary[name]
            self.params[name] = np.atleast_1d(np.asarray(stats["median"], float))
            sd.append(float(np.atleast_1d(np.asarray(stats["std"], float))[k]))
        for name in self.params:
            if np.size(self.params[name]) == 1 and np.ndim(lsq_result.params[name]) == 0:
                self.params[name] = float(np.atleast_1d(self.params[name])[0])
        self.covariance = np.diag(np.square(sd))
        self.diagnostics = dict(lsq_result.diagnostics, converged=bool(post.converged),
                                steps=POSTERIOR_STEPS)


def _fit(table, model, c):
    from .fitting import fit

    kw = dict(loss=c["loss"], solver=c["solver"], dtype=c["dtype"], starts=c["starts"],
              coarse=c["coarse"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = fit(table, model, **kw)
        if c.get("method", "lsq") == "posterior":
            from .fitting import sample_posterior

            post = sample_posterior(table, model, fit_result=res, walkers=32,
                                    steps=POSTERIOR_STEPS, seed=0, progress=False,
                                    dtype=c["dtype"])
            return _PosteriorRow(res, post)
        return res


def bench_config(c, seeds, log=lambda m: None, repeats=3):
    """One row: warm (compile) on seed 0, then the fits on ``seeds``, each timed as the
    median of ``repeats`` runs (a single run of a 10 ms fit is too noisy to rank)."""
    model = _model(c["model"])
    table, truth = make_table(c["model"], c["n"], 0)
    t0 = time.perf_counter()
    try:
        warm = _fit(table, model, c)
    except Exception as exc:
        return dict(c, label=config_label(c), error=f"{type(exc).__name__}: {exc}")
    cold = time.perf_counter() - t0
    walls, rels, ses, rms, conv, steps = [], [], [], [], 0, []
    for seed in seeds:
        table, truth = make_table(c["model"], c["n"], 1000 + seed)
        times = []
        for _ in range(max(1, repeats)):
            t0 = time.perf_counter()
            res = _fit(table, model, c)
            times.append(time.perf_counter() - t0)
        walls.append(statistics.median(times))
        rel, in_se = param_errors(res, model, truth)
        rels.append(rel)
        ses.append(in_se)
        rms.append(res.diagnostics["residual_rms"])
        steps.append(res.diagnostics["steps"])
        conv += bool(res.diagnostics["converged"])
    row = dict(c, label=config_label(c), seeds=len(seeds),
               compile_s=float(warm.diagnostics["compile_time_s"]), cold_s=cold,
               wall_s=statistics.median(walls), wall_min_s=min(walls),
               rel_err=statistics.median(rels), rel_err_max=max(rels),
               err_se=statistics.median(ses), err_se_max=max(ses),
               residual_rms=statistics.median(rms), steps=statistics.median(steps),
               converged=f"{conv}/{len(seeds)}", error="")
    log(f"{row['label']}: {row['wall_s'] * 1e3:.1f} ms, rel. error {row['rel_err']:.2e}, "
        f"{row['err_se']:.2f} SE, compile {row['compile_s']:.1f} s")
    return row


def bench_baseline(fn, model_name, n, seeds):
    """A baseline row from ``fn(table, truth)`` (see the module docstring)."""
    table, truth = make_table(model_name, n, 0)
    fn(table, truth)
    walls, rels, label = [], [], "baseline"
    for seed in seeds:
        table, truth = make_table(model_name, n, 1000 + seed)
        out = fn(table, truth)
        label = out.get("label", label)
        walls.append(float(out["wall_s"]))
        t = truth
        rel = 0.0
        for k, v in out["params"].items():
            tv = np.atleast_1d(np.asarray(t[k], float))
            rel = max(rel, float(np.max(np.abs(np.atleast_1d(v) - tv) / np.abs(tv))))
        rels.append(rel)
    return dict(DEFAULT, model=model_name, n=n, label=label, solver=label, seeds=len(seeds),
                wall_s=statistics.median(walls), rel_err=statistics.median(rels),
                baseline=True, error="")


def problem_key(row):
    """Rows with the same key fit the same tables (model and sample count): only they are
    compared on the Pareto front."""
    return (row.get("model"), row.get("n"))


def pareto_by_problem(rows):
    """Indices of the rows on the Pareto front of their problem (:func:`problem_key`), with
    differences below :data:`TIE` counted as ties."""
    keys = {}
    for i, r in enumerate(rows):
        keys.setdefault(problem_key(r), []).append(i)
    front = set()
    for idx in keys.values():
        front |= {idx[k] for k in pareto_front([rows[i] for i in idx], tie=TIE)}
    return front


#: Relative differences of wall time and of error below this are ties on the Pareto front:
#: rows doing identical work (the default and ``starts=1`` when the grid has one basin)
#: differed by 7 % to 42 % between three runs of the median-of-3 timing on the idle machine
#: (this 20 % is a chosen tolerance, not a measured bound), and errors
#: of solvers stopping at the same optimum differ in the fourth digit.
TIE = 0.2


def pareto_front(rows, tie=0.0):
    """Indices of the rows not dominated in (wall time, relative error).

    Row ``b`` dominates row ``a`` when it is no worse in both and better by more than the
    relative ``tie`` in at least one (``tie=0``: the strict definition).
    """
    ok = [i for i, r in enumerate(rows) if not r.get("error")]
    front = []
    for i in ok:
        a = rows[i]
        dominated = any(
            rows[j]["wall_s"] <= a["wall_s"] * (1 + tie)
            and rows[j]["rel_err"] <= a["rel_err"] * (1 + tie)
            and (rows[j]["wall_s"] < a["wall_s"] * (1 - tie)
                 or rows[j]["rel_err"] < a["rel_err"] * (1 - tie))
            for j in ok if j != i)
        if not dominated:
            front.append(i)
    return front


def pareto_plot(rows, path, groups=None):
    """Wall time against parameter error, log-log, one point per row; the front joined."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    groups = groups or [list(range(len(rows)))]
    fig, axes = plt.subplots(1, len(groups), figsize=(6.5 * len(groups), 5), squeeze=False)
    for ax, (title, idx) in zip(axes[0], groups):
        sub = [rows[i] for i in idx if not rows[i].get("error")]
        front = pareto_front(sub)
        for k, r in enumerate(sub):
            marker = "*" if r.get("baseline") else ("D" if r["label"] == "default" else "o")
            color = "C3" if k in front else "C0"
            ax.scatter(r["wall_s"], max(r["rel_err"], 1e-12), marker=marker, color=color,
                       s=90 if marker != "o" else 40, zorder=3)
            ax.annotate(r["label"], (r["wall_s"], max(r["rel_err"], 1e-12)), fontsize=7,
                        xytext=(4, 3), textcoords="offset points")
        pts = sorted((sub[k]["wall_s"], sub[k]["rel_err"]) for k in front)
        if pts:
            ax.plot(*zip(*pts), color="C3", lw=1, ls="--", label="Pareto front")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("median wall time per fit (s, compile excluded)")
        ax.set_ylabel("median max relative parameter error")
        ax.set_title(title, fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------- skip table
def _median_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def skip_table(n_eval=100_000, n_fit=2_000, repeats=7, fit_seeds=3, fit=True,
               log=lambda m: None):
    """Eval and fit cost of each component switched off/on (see the module docstring)."""
    import jax
    import jax.numpy as jnp

    from .model import Model

    cases = [
        ("iso, RGB (baseline)", dict(), dict(alpha=0.1225, f0=RGB), None),
        ("aniso", dict(anisotropic=True),
         dict(alpha_x=0.36, alpha_y=0.0625, rotation=0.5, f0=RGB), None),
        ("diffuse on", dict(diffuse=True), dict(alpha=0.36, f0=RGB, diffuse_albedo=[0.1] * 3),
         None),
        ("multiscatter on", dict(multiscatter=True), dict(alpha=0.36, f0=RGB), None),
        ("fixed F0", dict(), dict(alpha=0.1225, f0=RGB), {"f0": RGB}),
        ("monochrome", dict(), dict(alpha=0.1225, f0=[0.64]), None),
    ]
    rng = np.random.default_rng(0)
    from .stress import uniform_hemisphere

    def hemi(k):
        return uniform_hemisphere(k, rng)

    wi, wo = jnp.asarray(hemi(n_eval)), jnp.asarray(hemi(n_eval))
    prepared = []
    for label, cfg, truth, fix in cases:
        model = Model(**cfg)
        p = model.params(**truth)
        jax.block_until_ready(model.eval(p, wi, wo))  # compile
        prepared.append((label, model, p))
    # Interleave the repeats so that load affects every case alike.
    times = {label: [] for label, _, _ in prepared}
    for _ in range(repeats):
        for label, model, p in prepared:
            t0 = time.perf_counter()
            jax.block_until_ready(model.eval(p, wi, wo))
            times[label].append(time.perf_counter() - t0)
    rows = []
    base_eval = statistics.median(times[cases[0][0]])
    for (label, cfg, truth, fix), (_, model, _) in zip(cases, prepared):
        ev = statistics.median(times[label])
        row = dict(case=label, eval_ms=ev * 1e3, eval_ratio=ev / base_eval)
        rows.append(row)
    if fit:
        from .fitting import fit as _fit_fn
        from .fitting._compile import COMPILE_STATS

        fit_times = {}
        for label, cfg, truth, fix in cases:
            model = Model(**cfg)
            tables = []
            for seed in range(fit_seeds + 1):
                r = np.random.default_rng(seed)
                a, b = hemi(n_fit), hemi(n_fit)
                with jax.enable_x64(True):
                    f = np.asarray(model.eval(model.params(**truth, dtype=jnp.float64), a, b))
                y = f * np.exp(NOISE_SIGMA * r.standard_normal(f.shape))
                from .data import MeasurementTable

                tables.append(MeasurementTable.from_arrays(a, b, y))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                c0 = COMPILE_STATS["count"]
                warm = _fit_fn(tables[0], model, fix=fix)
                compiles = COMPILE_STATS["count"] - c0
                ts = []
                for t in tables[1:]:
                    t0 = time.perf_counter()
                    _fit_fn(t, model, fix=fix)
                    ts.append(time.perf_counter() - t0)
            fit_times[label] = (statistics.median(ts), warm.diagnostics["compile_time_s"],
                                compiles, warm.diagnostics["n_free"])
            log(f"skip table fit {label}: {fit_times[label][0] * 1e3:.1f} ms")
        base_fit = fit_times[cases[0][0]][0]
        for row in rows:
            ft, cs, nc, nfree = fit_times[row["case"]]
            row.update(fit_ms=ft * 1e3, fit_ratio=ft / base_fit, fit_compile_s=cs,
                       fit_compiles=nc, n_free=nfree)
    return rows


def compile_counts(n=1_000, repeats=3):
    """COMPILE_STATS over repeated fits: the same configuration and shape, then a new shape."""
    from .fitting._compile import COMPILE_STATS
    from .model import Model

    model = Model()
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for k, size in enumerate([n] * repeats + [n + 1, n + 1]):
            from .fitting import fit as _fit_fn

            table, _ = make_table("iso", size, 50 + k)
            c0, s0 = COMPILE_STATS["count"], COMPILE_STATS["seconds"]
            t0 = time.perf_counter()
            _fit_fn(table, model)
            out.append(dict(fit=k + 1, n=size, compilations=COMPILE_STATS["count"] - c0,
                            compile_s=COMPILE_STATS["seconds"] - s0,
                            wall_s=time.perf_counter() - t0))
    return out


_IMPORT_PATHS = {
    "import microfit": "import microfit",
    "import microfit + Model.eval": (
        "import microfit, jax.numpy as jnp; m = microfit.Model(); "
        "m.eval(m.params(alpha=0.1, f0=0.5), jnp.ones((1, 3)) / 3 ** 0.5, "
        "jnp.ones((1, 3)) / 3 ** 0.5).block_until_ready()"),
    "microfit fit --help (cli)": (
        "import microfit.cli as c\ntry:\n    c.main(['fit', '--help'])\nexcept SystemExit:\n"
        "    pass"),
    "import microfit.stress": "import microfit.stress",
    "import microfit.bench": "import microfit.bench",
    "import microfit.plot": "import microfit.plot",
    "import microfit.fitting.posterior": "import microfit.fitting.posterior",
}


def import_table(repeats=3, paths=None):
    """Wall time and optional packages imported, per path, in fresh subprocesses."""
    rows = []
    for label, code in _IMPORT_PATHS.items():
        if paths is not None and label not in paths:
            continue
        script = (
            "import time, sys, json, contextlib, io\n"
            "t0 = time.perf_counter()\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            + "\n".join("    " + line for line in code.splitlines()) + "\n"
            "dt = time.perf_counter() - t0\n"
            f"mods = [m for m in {OPTIONAL_PACKAGES!r} if m in sys.modules]\n"
            "print(json.dumps({'s': dt, 'mods': mods}))\n")
        times, mods, err = [], [], ""
        for _ in range(repeats):
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-c", script], capture_output=True,
                                  text=True)
            total = time.perf_counter() - t0
            if proc.returncode != 0:
                err = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "failed"
                break
            out = json.loads(proc.stdout.strip().splitlines()[-1])
            times.append((out["s"], total))
            mods = out["mods"]
        rows.append(dict(path=label,
                         in_process_s=statistics.median(t[0] for t in times) if times else None,
                         process_s=statistics.median(t[1] for t in times) if times else None,
                         optional_imported=",".join(mods) or "none", error=err))
    return rows


# ---------------------------------------------------------------------- driver and output
def run_bench(matrix=None, seeds=3, quick=False, skip=True, imports=True, baseline=None,
              log=lambda m: None):
    """Run the bench; returns a dict with ``rows``, ``skip``, ``compile``, ``imports``."""
    import jax

    t_start = time.perf_counter()
    matrix = quick_matrix() if matrix is None and quick else (matrix or default_matrix())
    from .stress import multiscatter_available

    notes = []
    if not multiscatter_available():
        matrix = [c for c in matrix if c["model"] != "multiscatter"]
        notes.append("multiscatter not available: its rows skipped")
    seed_list = list(range(seeds))
    repeats = 1 if quick else 3
    # Warm the process (allocator, thread pool, lazily compiled helpers) so that the first
    # row is not timed cold: untimed, on the first configuration.
    warm = bench_config(matrix[0], seed_list[:1], repeats=1)
    rows = [bench_config(c, seed_list, log,
                         repeats=1 if c.get("method") == "posterior" else repeats)
            for c in matrix]
    if rows and not warm.get("error"):
        rows[0]["compile_s"] = warm["compile_s"]  # compiled by the warm-up
    if baseline is not None:
        for n in sorted({c["n"] for c in matrix if c["model"] == "iso"}):
            rows.append(bench_baseline(baseline, "iso", n, seed_list))
    else:
        notes.append("no baseline (--baseline FILE.py:FUNCTION puts e.g. scipy on the plot)")
    out = dict(rows=rows, notes=notes, quick=quick, seeds=seeds, repeats=repeats,
               jax=jax.__version__,
               python=platform.python_version(), machine=platform.machine())
    if skip:
        t0 = time.perf_counter()
        out["skip"] = skip_table(n_eval=10_000 if quick else 100_000,
                                 n_fit=500 if quick else 2_000,
                                 repeats=5 if quick else 9, fit_seeds=2 if quick else 3,
                                 fit=not quick, log=log)
        out["compile"] = compile_counts(n=300 if quick else 1_000,
                                        repeats=2 if quick else 3)
        out["skip_s"] = time.perf_counter() - t0
    if imports:
        out["imports"] = import_table(repeats=1 if quick else 3)
    out["wall_s"] = time.perf_counter() - t_start
    return out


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


def format_markdown(out, command=None, plot_name="bench_pareto.png"):
    lines = ["# microfit bench", ""]
    if command:
        lines += [f"Command: `{command}` (wall time {out['wall_s']:.0f} s; jax {out['jax']}, "
                  f"python {out['python']}, {out['machine']}).", ""]
    lines += [f"Each row: compile once, then {out['seeds']} seeds, each the median of "
              f"{out.get('repeats', 1)} timed fits; medians over the seeds. Parameter error: max "
              "over the free entries of |p - t| / |t| (rotation: / pi); in SE: max |p - t| / "
              f"stderr. Tables: the model on uniform random pairs, log-normal noise sigma = "
              f"{NOISE_SIGMA}. Default: {config_label(DEFAULT)} = "
              + ", ".join(f"{k}={v}" for k, v in DEFAULT.items()) + ".", "",
              f"![Pareto plot]({plot_name})", ""]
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


def _groups(rows):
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


def write_outputs(out, out_dir, command=None, force=False):
    from .io._atomic import atomic_write

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    front = pareto_by_problem(out["rows"])
    for i, r in enumerate(out["rows"]):
        r["pareto"] = i in front
    paths = {k: out_dir / f"bench.{k}" for k in ("csv", "json", "md")}
    paths["png"] = out_dir / "bench_pareto.png"
    for p in paths.values():
        if p.exists() and not force:
            raise FileExistsError(f"{p}: already exists (use --force to overwrite)")
    atomic_write(paths["csv"], rows_csv(out["rows"]), force=force)
    atomic_write(paths["json"], json.dumps(out, indent=1, default=_jsonable) + "\n", force=force)
    tmp = out_dir / ".bench_pareto.tmp.png"
    pareto_plot(out["rows"], tmp, _groups(out["rows"]))
    tmp.replace(paths["png"])
    atomic_write(paths["md"], format_markdown(out, command, paths["png"].name), force=force)
    return paths


def _jsonable(obj):
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def load_baseline(spec):
    """``FILE.py:FUNCTION`` -> the function (loaded by path; nothing of benchmarks/ imported)."""
    import importlib.util

    path, sep, name = spec.rpartition(":")
    if not sep or not path:
        raise ValueError(f"--baseline needs FILE.py:FUNCTION, got {spec!r}")
    mod_spec = importlib.util.spec_from_file_location("_microfit_bench_baseline", path)
    if mod_spec is None:
        raise ValueError(f"cannot load {path}")
    mod = importlib.util.module_from_spec(mod_spec)
    sys.path.insert(0, str(Path(path).resolve().parent))
    mod_spec.loader.exec_module(mod)
    return getattr(mod, name)


def add_arguments(parser):
    """Add the ``microfit bench`` options to an argparse parser."""
    parser.add_argument("--quick", action="store_true", help="a small matrix (about a minute)")
    parser.add_argument("--out-dir", default="benchmarks/results", metavar="DIR",
                        help="where bench.csv/.json/.md and bench_pareto.png go")
    parser.add_argument("--seeds", type=int, default=None,
                        help="tables per configuration (default 3; quick 2)")
    parser.add_argument("--max-n", type=int, default=1_000_000,
                        help="largest sample count of the full matrix")
    parser.add_argument("--no-skip-table", action="store_true",
                        help="skip the eval/fit cost and compile-count tables")
    parser.add_argument("--no-imports", action="store_true", help="skip the import table")
    parser.add_argument("--baseline", metavar="FILE.py:FUNCTION",
                        help="an extra baseline on the plot (e.g. scipy; see the docs)")
    parser.add_argument("--force", action="store_true", help="overwrite existing outputs")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    return parser


def main(argv=None) -> int:
    """``microfit bench``: 0 on success, 2 on bad use or unwritable output."""
    parser = add_arguments(argparse.ArgumentParser(
        prog="microfit bench",
        description="Run time against error of fit configurations; cost of model components."))
    args = parser.parse_args(argv)
    log = (lambda m: None) if args.quiet else (lambda m: print(f"[bench] {m}", file=sys.stderr))
    try:
        baseline = load_baseline(args.baseline) if args.baseline else None
    except (ValueError, OSError, AttributeError) as exc:
        print(f"microfit bench: error: {exc}", file=sys.stderr)
        return 2
    seeds = args.seeds if args.seeds is not None else (2 if args.quick else 3)
    matrix = None if args.quick else default_matrix(args.max_n)
    out = run_bench(matrix, seeds=seeds, quick=args.quick, skip=not args.no_skip_table,
                    imports=not args.no_imports, baseline=baseline, log=log)
    command = "microfit bench " + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        paths = write_outputs(out, args.out_dir, command.strip(), args.force)
    except (OSError, FileExistsError) as exc:
        print(f"microfit bench: error: {exc}", file=sys.stderr)
        return 2
    log(f"wrote {', '.join(str(p) for p in paths.values())} ({out['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
