"""Fit wall time and parameter error: microfit against scipy.optimize.least_squares, same run.

The problem: isotropic GGX (height-correlated Smith, Schlick RGB F0; 4 free parameters),
copper-like truth ``alpha = 0.1225``, ``F0 = (0.95, 0.64, 0.54)``, direction pairs uniform
over the hemisphere above 2 degrees, 1 % log-normal noise (``y = f exp(0.01 e)``; the
default log loss is its maximum-likelihood estimator). For each N and solver (``lm``,
microfit's own Levenberg-Marquardt on the normal equations, next to ``optimistix-lm``,
optimistix's; then gauss-newton, dogleg, bfgs):

- microfit: ``microfit.fit(table, model, solver=...)`` as a user calls it (data-driven grid
  initialisation, multi-start and coarse-to-fine included), run once to compile (reported
  separately: ``diagnostics["compile_time_s"]`` and the cold wall time), then timed;
- microfit ``lm`` from a given start (``init=``): the same start as the scipy rows;
- scipy ``least_squares`` on the plain-numpy model (``numpy_model.py``, proven equal to
  microfit's BRDF by ``tests/core/test_numpy_model.py``) with the same log loss (same ``eps``),
  from microfit's grid start (the best candidate of microfit's own grid, computed once): method
  ``lm`` and ``trf`` (with bounds) with scipy's default finite differences, and ``lm`` with
  the exact analytic Jacobian (the strongest baseline). scipy's ``nfev`` (and ``njev``) are
  reported; for ``lm`` with finite differences ``nfev`` includes the Jacobian's evaluations.
- a far fixed start (``alpha = 0.4``, ``F0 = 0.5``) for microfit ``lm`` and scipy ``lm``.

Parameter error = max over the free parameters of ``|p - truth| / truth``; the statistical
floor = max of microfit's reported ``stderr / truth`` (the error one should expect).

Then 1,000 batched fits of 10^3 samples (random truths) with ``microfit.fitting.fit_batch``
against a loop of scipy ``lm`` fits over the same tables from the same grid starts, and a
profile of where one microfit fit at N = 10^5 (and ``fit_batch``) spends its time.

Timings are medians over ``--repeats`` runs, interleaved (microfit and scipy alternate inside
every repeat), so machine load affects both alike; quote the ratios. Results go to
``results/fit.md``.

    python -m benchmarks.bench_fit             # full run
    python -m benchmarks.bench_fit --quick     # a couple of minutes
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
import warnings

import numpy as np

import jax

jax.config.update("jax_enable_x64", True)

from benchmarks.common import RESULTS as RESULTS_DIR  # noqa: E402
from benchmarks.common import markdown_table, write_result  # noqa: E402

import jax.numpy as jnp  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

import microfit  # noqa: E402
from microfit.fitting import batch as mf_batch  # noqa: E402
from microfit.frames import uniform_hemisphere  # noqa: E402
from microfit import cache as _compile  # noqa: E402
from microfit.fitting import internals, lsq  # noqa: E402
from microfit.fitting import result as mf_result  # noqa: E402
from microfit.fitting.internals import BATCH_AXES, DAMPING, Layout, Limits  # noqa: E402
from microfit.fitting.internals import prepare, prepare_stacked  # noqa: E402
from microfit.fitting.internals import solve as mf_solve  # noqa: E402
from benchmarks.numpy_model import LogResidualProblem, NumpyBRDF  # noqa: E402

TRUTH = dict(alpha=0.1225, f0=np.array([0.95, 0.64, 0.54]))
FAR_START = dict(alpha=0.4, f0=np.array([0.5, 0.5, 0.5]))
NOISE = 0.01
#: microfit's own Levenberg-Marquardt ("lm") next to optimistix's ("optimistix-lm").
SOLVERS = ("lm", "optimistix-lm", "gauss-newton", "dogleg", "bfgs")
MODEL = microfit.Model(ndf="ggx")
BRDF = NumpyBRDF("ggx")


# ---------------------------------------------------------------------- data and errors
def make_table(n, seed, truth=TRUTH):
    """``(MeasurementTable, wi, wo, y)`` with 1 % log-normal noise around ``truth``."""
    rng = np.random.default_rng(seed)
    wi, wo = uniform_hemisphere(n, rng), uniform_hemisphere(n, rng)
    f = BRDF.eval(truth, wi, wo)
    y = f * np.exp(NOISE * rng.standard_normal(f.shape))
    return microfit.MeasurementTable.from_arrays(wi, wo, y), wi, wo, y


def entries(params):
    return np.concatenate([[float(params["alpha"])], np.asarray(params["f0"], float)])


def max_rel_error(params, truth=TRUTH):
    t = entries(truth)
    return float(np.max(np.abs(entries(params) - t) / t))


def stderr_floor(result, truth=TRUTH):
    err = np.concatenate([[result.stderr["alpha"]], np.asarray(result.stderr["f0"])])
    return float(np.max(err / entries(truth)))


def microfit_eps(table):
    """The log floor ``eps`` (per channel) microfit uses for ``table``: the baseline uses it too."""
    with jax.enable_x64(True):
        return np.asarray(prepare(table, "log", {}, None, None, jnp.float64).eps, np.float64)


def problem_for(table, wi, wo, y, **kw):
    return LogResidualProblem(BRDF, wi, wo, y, eps=microfit_eps(table), **kw)


def grid_start(table, model=MODEL):
    """The start microfit's grid picks (the best candidate, :func:`internals.best_start`)."""
    return internals.best_start(table, model)


# ---------------------------------------------------------------------- the runners
def microfit_runner(table, solver, init=None):
    def run():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", microfit.ConvergenceWarning)
            kw = {} if init is None else dict(init={"alpha": init["alpha"], "f0": init["f0"]})
            res = microfit.fit(table, MODEL, solver=solver, **kw)
        d = res.diagnostics
        return dict(params=res.params, converged=d["converged"], steps=d["steps"],
                    compile_s=d["compile_time_s"], floor=stderr_floor(res), result=res)
    return run


def scipy_runner(problem, x0, method, analytic):
    def run():
        problem.nfev = problem.njev = 0
        kw = dict(method=method)
        if analytic:
            kw["jac"] = problem.jacobian
        if method == "trf":
            kw["bounds"] = problem.bounds()
        sol = least_squares(problem.residual, x0, **kw)
        p = problem.params(sol.x)
        return dict(params=p, converged=bool(sol.success), steps=int(sol.nfev),
                    njev=sol.njev, status=sol.status, calls=problem.nfev)
    return run


def interleaved(runners, repeats):
    """Warm every runner once, then time them in turn ``repeats`` times; medians."""
    cold = {}
    info = {}
    for name, run in runners.items():
        t0 = time.perf_counter()
        info[name] = run()
        cold[name] = time.perf_counter() - t0
    times = {name: [] for name in runners}
    cpu = {name: [] for name in runners}
    for _ in range(repeats):
        for name, run in runners.items():
            c0 = time.process_time()
            t0 = time.perf_counter()
            out = run()
            times[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
            info[name] = out
    return {name: dict(info[name], wall=statistics.median(times[name]), cold=cold[name],
                       cpu=statistics.median(cpu[name]),
                       spread=(min(times[name]), max(times[name])))
            for name in runners}


# ---------------------------------------------------------------------- fit vs N
def bench_sizes(sizes, solvers, repeats, scipy_max_n, seed=0, full=True):
    rows = []
    for n in sizes:
        table, wi, wo, y = make_table(n, seed + n)
        problem = problem_for(table, wi, wo, y)
        start = grid_start(table)
        runners = {}
        for s in solvers:
            runners[f"microfit {s}"] = microfit_runner(table, s)
        runners["microfit lm, init = grid start"] = microfit_runner(table, "lm", init=start)
        if full:
            runners["microfit lm, init = far start"] = microfit_runner(table, "lm",
                                                                       init=FAR_START)
        if n <= scipy_max_n:
            x0 = problem.to_x(start)
            runners["scipy lm (2-point J), grid start"] = scipy_runner(problem, x0, "lm", False)
            if full:
                runners["scipy trf (2-point J, bounds), grid start"] = scipy_runner(
                    problem, x0, "trf", False)
            runners["scipy lm (analytic J), grid start"] = scipy_runner(problem, x0, "lm", True)
            if full:
                runners["scipy lm (2-point J), far start"] = scipy_runner(
                    problem, problem.to_x(FAR_START), "lm", False)
                naive = problem_for(table, wi, wo, y, recompute_geometry=True)
                runners["scipy lm (2-point J), grid start, geometry recomputed per call"] = (
                    scipy_runner(naive, x0, "lm", False))
        reps = repeats if n < 10**6 else max(3, repeats // 2)
        out = interleaved(runners, reps)
        ref = out.get("scipy lm (2-point J), grid start", {})
        floor = out[f"microfit {solvers[0]}"]["floor"]
        for name, r in out.items():
            rows.append(dict(n=n, name=name, wall=r["wall"], cpu=r["cpu"], cold=r["cold"],
                             spread=r["spread"], compile_s=r.get("compile_s"),
                             steps=r["steps"], njev=r.get("njev"), calls=r.get("calls"),
                             converged=r["converged"], err=max_rel_error(r["params"]),
                             floor=floor,
                             ratio=(ref["wall"] / r["wall"]) if ref else None,
                             ratio_cpu=(ref["cpu"] / r["cpu"]) if ref else None))
            print(f"N={n:>8} {name:45s} {r['wall'] * 1e3:9.1f} ms  err {rows[-1]['err']:.2e}"
                  f" (floor {floor:.1e})  steps/nfev {r['steps']}"
                  + (f"  x{rows[-1]['ratio']:.2f} vs scipy-lm (CPU x{rows[-1]['ratio_cpu']:.2f})"
                     if ref else ""), flush=True)
    return rows


def sizes_table(rows):
    out = []
    for r in rows:
        is_mf = r["name"].startswith("microfit")
        out.append((
            f"{r['n']:,}", r["name"], f"{r['wall'] * 1e3:.1f}",
            f"{r['spread'][0] * 1e3:.0f}-{r['spread'][1] * 1e3:.0f}",
            f"{r['compile_s']:.1f} / {r['cold']:.1f}" if is_mf else "",
            (f"{r['steps']}" if is_mf else
             f"{r['steps']} / {r['njev'] if r['njev'] is not None else '-'} / {r['calls']}"),
            "yes" if r["converged"] else "**no**",
            f"{r['err']:.2e}", f"{r['floor']:.1e}",
            f"{r['ratio']:.1f}x" if r["ratio"] else "",
            f"{r['cpu'] * 1e3:.1f}",
            f"{r['ratio_cpu']:.1f}x" if r["ratio_cpu"] else "",
        ))
    return markdown_table(
        ["N", "fit", "median wall ms", "min-max ms", "compile s / cold wall s",
         "microfit steps, or scipy nfev / njev / residual calls", "converged",
         "max rel error", "floor (stderr/truth)", "speed-up vs scipy lm (wall)",
         "median CPU ms", "speed-up (CPU)"], out)


# ---------------------------------------------------------------------- batch
def random_truths(count, rng):
    alphas = np.exp(rng.uniform(math.log(0.05), math.log(0.5), count))
    f0s = rng.uniform(0.04, 0.95, (count, 3))
    return [dict(alpha=float(a), f0=f) for a, f in zip(alphas, f0s)]


def batch_grid_starts(tables, model=MODEL):
    """Per-table grid starts, as ``fit_batch`` picks them
    (:func:`~microfit.fitting.internals.best_starts_stacked`)."""
    return internals.best_starts_stacked(tables, model)


def bench_batch(count, n, repeats, scipy_count, seed=12345):
    rng = np.random.default_rng(seed)
    truths = random_truths(count, rng)
    data = [make_table(n, seed + 1 + i, t) for i, t in enumerate(truths)]
    tables = [d[0] for d in data]
    starts = batch_grid_starts(tables[:scipy_count])

    def run_batch():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", microfit.ConvergenceWarning)
            res = mf_batch.fit_batch(tables, MODEL)
        return res

    def run_scipy():
        out = []
        for d, st in zip(data[:scipy_count], starts):
            prob = problem_for(*d)
            sol = least_squares(prob.residual, prob.to_x(st), method="lm")
            out.append((prob.params(sol.x), prob.nfev, sol.success))
        return out

    t0 = time.perf_counter()
    res = run_batch()
    cold = time.perf_counter() - t0
    compile_s = res.diagnostics["compile_time_s"]
    t_b, t_s, c_b, c_s = [], [], [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        res = run_batch()
        t_b.append(time.perf_counter() - t0)
        c_b.append(time.process_time() - c0)
        c0, t0 = time.process_time(), time.perf_counter()
        sc = run_scipy()
        t_s.append(time.perf_counter() - t0)
        c_s.append(time.process_time() - c0)
    wall_b = statistics.median(t_b)
    wall_s = statistics.median(t_s) * count / scipy_count
    cpu_b = statistics.median(c_b)
    cpu_s = statistics.median(c_s) * count / scipy_count
    err_b = [max_rel_error({"alpha": res.params["alpha"][i], "f0": res.params["f0"][i]}, t)
             for i, t in enumerate(truths)]
    err_s = [max_rel_error(p, t) for (p, _, _), t in zip(sc, truths)]
    floor = [float(np.max(np.concatenate([[res.stderr["alpha"][i]], res.stderr["f0"][i]])
                          / entries(t))) for i, t in enumerate(truths)]
    # Agreement of the two solutions on the tables both fitted, in units of the stderr.
    agree = [float(np.max(np.abs(entries({"alpha": res.params["alpha"][i], "f0": res.params["f0"][i]})
                                 - entries(p))
                          / np.concatenate([[res.stderr["alpha"][i]], res.stderr["f0"][i]])))
             for i, (p, _, _) in enumerate(sc)]
    summary = dict(
        count=count, n=n, scipy_count=scipy_count, wall_batch=wall_b, wall_scipy=wall_s,
        cold=cold, compile_s=compile_s, ratio=wall_s / wall_b, cpu_batch=cpu_b,
        cpu_scipy=cpu_s, ratio_cpu=cpu_s / cpu_b,
        chunks=res.diagnostics.get("chunks"), converged=float(np.mean(res.converged)),
        steps_median=float(np.median(res.steps)), steps_max=int(np.max(res.steps)),
        err_batch=float(np.median(err_b)), err_scipy=float(np.median(err_s)),
        err_batch_max=float(np.max(err_b)), floor=float(np.median(floor)),
        nfev_median=float(np.median([nf for _, nf, _ in sc])),
        scipy_ok=float(np.mean([ok for _, _, ok in sc])),
        agree_max=float(np.max(agree)),
        spread_b=(min(t_b), max(t_b)), spread_s=(min(t_s), max(t_s)),
    )
    print(f"batch {count} x {n}: fit_batch {wall_b:.2f} s (cold {cold:.1f} s, compile "
          f"{compile_s:.1f} s), scipy loop {wall_s:.2f} s"
          + (f" (scaled from {scipy_count})" if scipy_count < count else "")
          + f" -> x{summary['ratio']:.2f} (CPU x{summary['ratio_cpu']:.2f})", flush=True)
    return summary, tables


def batch_table(s):
    scaled = (f" (timed {s['scipy_count']}, scaled x{s['count'] / s['scipy_count']:g})"
              if s["scipy_count"] < s["count"] else "")
    rows = [
        ("microfit `fit_batch`", f"{s['wall_batch']:.2f}",
         f"{s['spread_b'][0]:.2f}-{s['spread_b'][1]:.2f}",
         f"{s['compile_s']:.1f} / {s['cold']:.1f}",
         f"median {s['steps_median']:.0f}, max {s['steps_max']} steps; {s['chunks']} chunks",
         f"{100 * s['converged']:.1f} %", f"{s['err_batch']:.2e} (max {s['err_batch_max']:.1e})",
         f"{s['floor']:.1e}", f"{s['ratio']:.1f}x", f"{s['cpu_batch']:.2f}",
         f"{s['ratio_cpu']:.1f}x"),
        ("scipy lm (2-point J) loop, grid starts" + scaled, f"{s['wall_scipy']:.2f}",
         f"{s['spread_s'][0]:.2f}-{s['spread_s'][1]:.2f}" + (" (timed part)" if scaled else ""),
         "", f"median {s['nfev_median']:.0f} residual calls", f"{100 * s['scipy_ok']:.1f} %",
         f"{s['err_scipy']:.2e}", f"{s['floor']:.1e}", "1.0x", f"{s['cpu_scipy']:.2f}", "1.0x"),
    ]
    return markdown_table(
        ["fits", "median wall s", "min-max s", "compile s / cold wall s", "work",
         "converged", "median max rel error", "median floor", "speed-up (wall)",
         "median CPU s", "speed-up (CPU)"], rows)


# ---------------------------------------------------------------------- profiles
class Profiler:
    """Wrap named functions with timers (blocking on JAX results); ``restore()`` undoes it."""

    def __init__(self):
        self.records = []  # (label, seconds, compile seconds)
        self._saved = []

    def wrap(self, owner, attr, label=None, key=None):
        if not hasattr(owner, attr):
            self.records.append((f"(missing: {attr})", 0.0, 0.0))
            return
        original = getattr(owner, attr)
        label = label or attr
        prof = self

        def timed(*args, **kwargs):
            c0 = _compile.COMPILE_STATS["seconds"]
            t0 = time.perf_counter()
            out = original(*args, **kwargs)
            leaves = jax.tree_util.tree_leaves(out)
            if any(isinstance(x, jax.core.Tracer) for x in leaves):
                return out  # called while tracing (a compile): nothing to time
            jax.block_until_ready(out)
            dt = time.perf_counter() - t0
            name = key(args, kwargs) if key else label
            prof.records.append((name, dt, _compile.COMPILE_STATS["seconds"] - c0))
            return out

        self._saved.append((owner, attr, original))
        setattr(owner, attr, timed)

    def restore(self):
        for owner, attr, original in reversed(self._saved):
            setattr(owner, attr, original)
        self._saved = []

    def summary(self):
        agg = {}
        for name, dt, comp in self.records:
            a = agg.setdefault(name, [0, 0.0, 0.0])
            a[0] += 1
            a[1] += dt
            a[2] += comp
        return agg


def _call_key(args, kwargs):
    jitted, static = args[0], args[1]
    name = getattr(jitted, "__name__", None) or getattr(getattr(jitted, "fun", None),
                                                       "__name__", str(jitted))
    name = {"solve_impl": "solve", "grid_starts": "grid init",
            "grid_starts_stacked": "grid init (batched)",
            "_solve_batch_impl": "solve (batched)",
            "_pool_step_impl": "solve (batched, pool chunk)"}.get(name, name)
    dyn = [a for a in args[2:]]
    n = None
    for a in jax.tree_util.tree_leaves(dyn[-1]):
        if getattr(a, "ndim", 0) >= 1 and a.shape[-1] > 50:
            n = a.shape
            break
    extra = ""
    if "solver" in static:
        extra = f", {static['solver']}, max_steps={static['max_steps']}"
    lanes = ""
    z0 = dyn[1] if len(dyn) > 1 else None
    if name.startswith("solve (batched") and z0 is not None:
        lanes = f", {z0.shape[0]} lanes"
    return f"`call`: {name}{extra}{lanes}" + (f", data {tuple(n)}" if n is not None else "")


def _median_profile(run, wraps, repeats):
    """``(total, profile)`` of the median of ``repeats`` profiled runs of ``run``."""
    runs = []
    for _ in range(repeats):
        prof, total, _ = _profile_with(run, wraps)
        runs.append((total, prof))
    runs.sort(key=lambda r: r[0])
    return runs[len(runs) // 2]


def _profile_with(fn, wrap_list):
    prof = Profiler()
    for owner, attr, label, key in wrap_list:
        prof.wrap(owner, attr, label, key)
    try:
        t0 = time.perf_counter()
        out = fn()
        total = time.perf_counter() - t0
    finally:
        prof.restore()
    return prof, total, out


#: ``refine_steps`` is not among them: with solver lm the refine is an lm solve that stops
#: once the Gauss-Newton step is negligible (``refine_steps`` applies to the other solvers).
WHAT_IF = {
    "defaults (starts=3, rtol=1e-8, atol=1e-10, step_tol=0.01)": {},
    "starts=1": dict(starts=1),
    "rtol=1e-6, atol=1e-9": dict(rtol=1e-6, atol=1e-9),
    "coarse=1000": dict(coarse=1000),
    "step_tol=0.1": dict(step_tol=0.1),
    "starts=1, rtol=1e-6, atol=1e-9, step_tol=0.1": dict(
        starts=1, rtol=1e-6, atol=1e-9, step_tol=0.1),
}
#: Those that need no new compilation (the quick run's subset; step_tol is static for lm).
WHAT_IF_QUICK = ("defaults (starts=3, rtol=1e-8, atol=1e-10, step_tol=0.01)",
                 "starts=1", "rtol=1e-6, atol=1e-9")


def bench_what_if(table, names, repeats):
    """``microfit.fit`` at N = 10^5 with its public knobs turned: time, steps, error."""

    def runner(kw):
        def run():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", microfit.ConvergenceWarning)
                res = microfit.fit(table, MODEL, **kw)
            return dict(params=res.params, converged=res.converged, steps=res.diagnostics["steps"],
                        floor=stderr_floor(res), compile_s=res.diagnostics["compile_time_s"],
                        refine=res.diagnostics.get("refine_s"))
        return run

    out = interleaved({k: runner(WHAT_IF[k]) for k in names}, repeats)
    rows = []
    base = out[names[0]]
    for k in names:
        r = out[k]
        rows.append((k, f"{r['wall'] * 1e3:.1f}", f"{r['cpu'] * 1e3:.1f}",
                     f"{base['cpu'] / r['cpu']:.2f}x", r["steps"],
                     "yes" if r["converged"] else "**no**",
                     f"{max_rel_error(r['params']):.2e}", f"{r['floor']:.1e}"))
        print(f"what-if {k:60s} wall {r['wall'] * 1e3:7.1f} ms cpu {r['cpu'] * 1e3:7.1f} ms "
              f"steps {r['steps']} err {max_rel_error(r['params']):.2e}", flush=True)
    return markdown_table(["`microfit.fit` keywords", "median wall ms", "median CPU ms",
                           "CPU speed-up vs defaults", "steps", "converged", "max rel error",
                           "floor"], rows)


def profile_fit(n, repeats):
    """Breakdown of one warm ``microfit.fit`` at N = n (median total over repeats)."""
    table, _, _, _ = make_table(n, 777)
    fit = microfit_runner(table, "lm")
    cold = fit()  # compile
    wraps = [
        (_compile, "call", None, _call_key),
        (lsq, "subsample", "`subsample` (numpy)", None),
        (lsq, "prepare", "`prepare` (numpy -> device, geometry and data terms)", None),
        (lsq, "assess", "`assess` (numpy covariance + convergence check)", None),
        (mf_result.FitResult, "build", "`FitResult.build`", None),
        (Layout, "jacobian_diag", "`Layout.jacobian_diag` (op-by-op JAX)", None),
    ]
    total, prof = _median_profile(fit, wraps, repeats)
    # Plain warm wall time without the wrappers (they block, which costs a little).
    plain = statistics.median([_timeit(fit) for _ in range(repeats)])
    return dict(total=total, plain=plain, agg=prof.summary(), cold_compile=cold["compile_s"],
                steps=cold["steps"]), table


def _timeit(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _timed_both(fn, repeats):
    """(median wall s, median CPU s) of ``fn()`` after one warm call."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def step_costs(table, n_coarse=internals.COARSE_SIZE, repeats=5, coarse=True):
    """Cost of the pieces of one solver step on the full table (and the coarse subsample).

    microfit's own functions on the prepared problem (``internals.prepare``: its geometry and data
    terms are computed once per table; its cost is a row too), and one solve per solver as
    the fit compiles it, per step: microfit's ``lm`` (normal equations, one pass over the
    data per step), optimistix's (``optimistix-lm``) and ``gauss-newton`` (the refine of the
    other solvers on the full table).
    """
    layout = Layout(("alpha", "f0"), (1, 3))
    out = []
    tabs = [("full", table)] + ([("coarse", internals.subsample(table, n_coarse, 0))]
                                if coarse else [])
    with jax.enable_x64(True):
        for label, tab in tabs:
            args = prepare(tab, "log", {}, None, None, jnp.float64)
            z = layout.pack({"alpha": jnp.asarray(0.13), "f0": jnp.asarray([0.9, 0.6, 0.5])})
            w, c = _timed_both(lambda: jax.block_until_ready(
                prepare(tab, "log", {}, None, None, jnp.float64)), repeats)
            out.append((label, tab.n_samples,
                        "`prepare` (geometry and data terms, once per table)", w, c))
            fns = {
                "residual `residual`": jax.jit(lambda z, a: internals.residual(
                    MODEL, layout, "log", z, a)),
                "sparse columns `columns` (r and the nonzero dr_c/dz per channel)": jax.jit(
                    lambda z, a: internals.columns(MODEL, layout, "log", z, a)),
                "Jacobian `jacobian` (stacked (N, P) per channel)": jax.jit(
                    lambda z, a: internals.jacobian(MODEL, layout, "log", z, a)),
                "`normal_terms` (J^T J, J^T r, r^T r)": jax.jit(
                    lambda z, a: internals.normal_terms(MODEL, layout, "log", z, a)),
            }
            for name, fn in fns.items():
                w, c = _timed_both(lambda: jax.block_until_ready(fn(z, args)), repeats)
                out.append((label, tab.n_samples, name, w, c))
            # Solves as the fit compiles them, tolerances 0 (and step_tol 0 for lm): they
            # run `steps` steps (lm may stop earlier once the step is negligible).
            steps = 4 if label == "full" else lsq.CHUNK_STEPS
            solvers = ("lm", "optimistix-lm") + (("gauss-newton",) if label == "full" else ())
            limits = Limits(np.float64(0.0), np.float64(0.0), np.int32(steps),
                            np.float64(DAMPING))
            for solver in solvers:
                static = dict(model=MODEL, layout=layout, loss="log", solver=solver,
                              max_steps=None if solver == "lm" else steps, step_tol=0.0,
                              absolute=False)
                call = lambda: jax.block_until_ready(  # noqa: E731
                    _compile.call(mf_solve, static, limits, z, args))
                k = max(int(call().steps), 1)
                w, c = _timed_both(call, repeats)
                extra = "initial" if solver == "lm" else "final"
                out.append((label, tab.n_samples,
                            f"`solve`, solver {solver} ({k} steps + {extra} normal terms), "
                            "per step", w / k, c / k))
    return out


def profile_batch(tables, repeats):
    def run():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", microfit.ConvergenceWarning)
            return mf_batch.fit_batch(tables, MODEL)

    run()
    wraps = [
        (_compile, "call", None, _call_key),
        (mf_batch, "prepare_stacked",
         "`prepare_stacked` (stack the tables, numpy -> device, geometry)", None),
        (mf_batch, "assess", "`assess` per lane (numpy)", None),
        (mf_result.FitResult, "build", "`FitResult.build` per lane", None),
        (Layout, "jacobian_diag", "`Layout.jacobian_diag` per lane (op-by-op JAX)", None),
    ]
    total, prof = _median_profile(run, wraps, repeats)
    return dict(total=total, agg=prof.summary())


def batch_step_costs(tables, repeats):
    """The device loop's pool chunk against the same work done lane by lane, unbatched.

    (Since session 10 ``fit_batch``'s ``"lm"`` runs ``fit``'s host loop over the pool,
    ``solve_pool``; ``pool_step`` with ``"lm"`` is the rule's reference inside one program,
    and the optimistix solvers' pool.)

    ``lanes`` tables of 10^3 samples: one ``_pool_step`` chunk (8 lm steps, the final normal
    terms and the in-JAX convergence check, vmapped), the unbatched ``solve`` of 8
    steps on one table (times ``lanes``), and one vmapped ``_normal_terms`` (the cost of one
    step's linearisation for every lane).
    """
    layout = Layout(("alpha", "f0"), (1, 3))
    lanes = len(tables)
    rows = []
    with jax.enable_x64(True):
        args = prepare_stacked(tables, "log", {}, None, None, jnp.float64)
        one_args = prepare(tables[0], "log", {}, None, None, jnp.float64)
        z = jnp.stack([layout.pack({"alpha": jnp.asarray(0.13), "f0": jnp.asarray([0.9, 0.6, 0.5])})
                       for _ in tables])
        # Tolerances and step_tol 0: no lane stops early (8 steps, unless a step is negligible).
        limits = Limits(np.float64(0.0), np.float64(0.0), np.int32(8), np.float64(DAMPING))
        static = dict(model=MODEL, layout=layout, loss="log", solver="lm", max_steps=None,
                      absolute=False, step_tol=0.0, bounded=layout.bounded)
        idx = jnp.arange(lanes)
        pool = lambda: jax.block_until_ready(  # noqa: E731
            _compile.call(internals.pool_step, static, limits, z, idx, args))
        k_pool = int(np.max(np.asarray(pool()[0].steps)))
        w, c = _timed_both(pool, repeats)
        rows.append((f"`pool_step`: one chunk, {lanes} lanes x {k_pool} lm steps (vmapped)",
                     w, c))
        one = dict(model=MODEL, layout=layout, loss="log", solver="lm", max_steps=None,
                   step_tol=0.0, absolute=False)
        solve = lambda: jax.block_until_ready(  # noqa: E731
            _compile.call(mf_solve, one, limits, z[0], one_args))
        k_one = int(solve().steps)
        w, c = _timed_both(solve, repeats * 3)
        rows.append((f"`solve`: one table x {k_one} lm steps, unbatched, times {lanes}",
                     w * lanes, c * lanes))
        nt = jax.jit(jax.vmap(lambda zz, a: internals.normal_terms(MODEL, layout, "log", zz, a),
                              in_axes=(0, BATCH_AXES)))
        w, c = _timed_both(lambda: jax.block_until_ready(nt(z, args)), repeats)
        rows.append((f"vmapped `normal_terms` over {lanes} lanes (one linearisation each)",
                     w, c))
        w, c = _timed_both(lambda: jax.block_until_ready(prepare(
            tables[0], "log", {}, None, None, jnp.float64)), repeats * 5)
        rows.append(("`prepare` of one table (10^3 samples)", w, c))
        w, c = _timed_both(lambda: jax.block_until_ready(prepare_stacked(
            tables, "log", {}, None, None, jnp.float64)), repeats)
        rows.append((f"`prepare_stacked` of the {lanes} tables", w, c))
    return markdown_table(["piece", "median wall ms", "median CPU ms"],
                          [(n, f"{w * 1e3:.1f}", f"{c * 1e3:.1f}") for n, w, c in rows])


def profile_table(prof, nested=()):
    """Rows sorted by time; functions called from inside others are marked (not additive)."""
    rows = []
    accounted = 0.0
    for name, (count, dt, comp) in sorted(prof["agg"].items(), key=lambda kv: -kv[1][1]):
        inner = any(name.startswith(p) for p in nested)
        if not inner:
            accounted += dt
        rows.append((name + (" (inside FitResult.build/_fit_impl)" if inner else ""), count,
                     f"{dt * 1e3:.1f}", f"{100 * dt / prof['total']:.0f} %"))
    rows.append(("everything else (Python glue in fit/fit_batch)", "",
                 f"{(prof['total'] - accounted) * 1e3:.1f}",
                 f"{100 * (prof['total'] - accounted) / prof['total']:.0f} %"))
    rows.append(("**total (with timers)**", "", f"{prof['total'] * 1e3:.1f}", "100 %"))
    return markdown_table(["piece", "calls", "ms", "share"], rows)


def _guarded(fn, *args, **kwargs):
    """``(fn(...), None)``, or ``(None, error text)`` if it raises (printed, not fatal)."""
    try:
        return fn(*args, **kwargs), None
    except Exception as exc:  # noqa: BLE001 - report and go on
        import traceback

        traceback.print_exc()
        return None, f"{type(exc).__name__}: {exc}".splitlines()[0]


# ---------------------------------------------------------------------- main
# ---------------------------------------------------------------------- latency
def fixed_cost(fit, repeats):
    """``(median wall s, median s inside the compiled programs, programs per fit)`` of warm
    calls of ``fit``: the difference is the fixed cost (Python, dispatch, host syncs).

    Every program runs through ``_compile.call``; here each call is timed up to the end of
    its program (``block_until_ready``), so the inside time includes the program's own
    dispatch and is an upper bound of its compute.
    """
    original = _compile.call
    inside = []

    def timed(jitted, static, *dynamic):
        t0 = time.perf_counter()
        out = jax.block_until_ready(original(jitted, static, *dynamic))
        inside[-1].append(time.perf_counter() - t0)
        return out

    fit()
    walls, sums, counts = [], [], []
    _compile.call = timed
    try:
        for _ in range(repeats):
            inside.append([])
            t0 = time.perf_counter()
            fit()
            walls.append(time.perf_counter() - t0)
            sums.append(sum(inside[-1]))
            counts.append(len(inside[-1]))
    finally:
        _compile.call = original
    return statistics.median(walls), statistics.median(sums), statistics.median(counts)


def bench_latency(n, repeats):
    """Warm in-process fits of ``n`` rows against scipy-lm from the same start, the fixed
    cost per fit, and the compilations a new row count in the same bucket adds."""
    table, wi, wo, y = make_table(n, 2024)
    problem = problem_for(table, wi, wo, y)
    start = grid_start(table)
    x0 = problem.to_x(start)
    c0 = _compile.COMPILE_STATS["count"]
    runners = {
        "microfit lm, init = grid start": microfit_runner(table, "lm", init=start),
        "microfit lm (defaults: grid + multi-start)": microfit_runner(table, "lm"),
        "scipy lm (2-point J), grid start": scipy_runner(problem, x0, "lm", False),
        "scipy lm (analytic J), grid start": scipy_runner(problem, x0, "lm", True),
    }
    out = interleaved(runners, repeats)
    first = _compile.COMPILE_STATS["count"] - c0
    other, *_ = make_table(n + 1, 2025)
    c1 = _compile.COMPILE_STATS["count"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", microfit.ConvergenceWarning)
        microfit.fit(other, MODEL, init=grid_start(other))
        microfit.fit(other, MODEL)
    again = _compile.COMPILE_STATS["count"] - c1
    ref = out["scipy lm (2-point J), grid start"]
    rows = [(name, f"{r['wall'] * 1e3:.2f}", f"{r['spread'][0] * 1e3:.2f}",
             f"{ref['wall'] / r['wall']:.2f}x", f"{r['cpu'] * 1e3:.2f}",
             f"{max_rel_error(r['params']):.2e}", r["steps"])
            for name, r in out.items()]
    costs = []
    for label, kw in (("init = grid start", dict(init=start)), ("defaults", {})):
        def fit(kw=kw):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", microfit.ConvergenceWarning)
                return microfit.fit(table, MODEL, **kw)
        wall, inside, calls = fixed_cost(fit, repeats)
        costs.append((label, f"{wall * 1e3:.2f}", f"{inside * 1e3:.2f}",
                      f"{(wall - inside) * 1e3:.2f}", calls))
    return dict(
        ratio=ref["wall"] / out["microfit lm, init = grid start"]["wall"],
        first=first, again=again,
        table=markdown_table(["fit", "median wall ms", "min ms", "speed-up vs scipy lm",
                              "median CPU ms", "max rel error", "steps / nfev"], rows),
        costs=markdown_table(["microfit.fit", "median wall ms", "inside programs ms",
                              "fixed cost ms", "programs per fit"], costs))


def latency_sections(lat, n, repeats):
    return [
        f"Warm in-process fits of N = {n:,} rows (the fit problem above), median of "
        f"{repeats} interleaved runs. Target ([latency] issue): microfit from the same start "
        ">= 3x faster than scipy lm; fixed cost per fit <= 1 ms.",
        "",
        lat["table"],
        "",
        f"microfit lm from the grid start is **{lat['ratio']:.2f}x** scipy lm (2-point J).",
        "",
        "Fixed cost: the warm wall time minus the time inside the compiled programs (each "
        "timed to its end; the difference is Python, argument handling and host syncs):",
        "",
        lat["costs"],
        "",
        f"Compilations: {lat['first']} for the first fits of {n:,} rows (from the grid start "
        f"and with defaults, this process), {lat['again']} for the same two fits of a table "
        f"of {n + 1:,} rows (same bucket).",
    ]


def _write(args, name, title, command, sections):
    """Write ``results/NAME.md``; an existing one only with ``--force`` (else the sections
    are printed and nothing is written)."""
    target = RESULTS_DIR / f"{name}.md"
    if args.no_write or (target.exists() and not args.force):
        print("\n".join(sections))
        if not args.no_write:
            print(f"(not written: {target} exists; --force to overwrite)")
        return
    print(f"wrote {write_result(name, title, command, sections, force=args.force)}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="N = 10^3 and 10^5, solvers lm and optimistix-lm only, fewer "
                        "baselines, 100 batched fits: a few minutes")
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--sizes", type=str, default=None, help="comma-separated N list")
    parser.add_argument("--solvers", type=str, default=None)
    parser.add_argument("--batch", type=int, default=None, help="number of batched fits")
    parser.add_argument("--scipy-batch", type=int, default=None,
                        help="scipy fits timed in the batch comparison (scaled to --batch)")
    parser.add_argument("--latency", action="store_true",
                        help="only the warm in-process latency at N = 10^3 "
                        "(results/fit_latency.md)")
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--force", action="store_true",
                        help="overwrite an existing results/*.md")
    args = parser.parse_args(argv)
    command = "python -m benchmarks.bench_fit" + " ".join(
        [""] + [a for a in (argv if argv is not None else sys.argv[1:])])
    if args.latency:
        repeats = args.repeats or 30
        n = int(float(args.sizes)) if args.sizes else 10**3
        lat = bench_latency(n, repeats)
        _write(args, "fit_latency", "Fit latency (warm, in process)", command,
               latency_sections(lat, n, repeats))
        return

    quick = args.quick
    repeats = args.repeats or 3
    sizes = ([int(float(s)) for s in args.sizes.split(",")] if args.sizes else
             ([10**3, 10**5] if quick else [10**3, 10**4, 10**5, 10**6]))
    solvers = (tuple(args.solvers.split(",")) if args.solvers else
               (("lm", "optimistix-lm") if quick else SOLVERS))
    n_batch = args.batch or (100 if quick else 1000)
    n_scipy_batch = args.scipy_batch or (n_batch if not quick else 100)
    t_start = time.perf_counter()

    rows = bench_sizes(sizes, solvers, repeats, scipy_max_n=max(sizes), full=not quick)
    batch, tables = bench_batch(n_batch, 1000, repeats, min(n_scipy_batch, n_batch))
    prof_n = 10**5
    prof, prof_table = profile_fit(prof_n, repeats)
    # The secondary sections must not lose the run when microfit's internals change.
    steps, steps_err = _guarded(step_costs, prof_table, repeats=repeats, coarse=not quick)
    prof_b, prof_b_err = _guarded(profile_batch, tables,
                                  max(1, repeats - 2) if not quick else 1)
    batch_steps, batch_steps_err = _guarded(batch_step_costs, tables[:128], repeats)
    what_if, what_if_err = _guarded(bench_what_if, prof_table,
                                    WHAT_IF_QUICK if quick else tuple(WHAT_IF), repeats)
    elapsed = time.perf_counter() - t_start

    ratio_rows = []
    for n in sizes:
        by = {r["name"]: r for r in rows if r["n"] == n}
        ref = by.get("scipy lm (2-point J), grid start")
        ref_a = by.get("scipy lm (analytic J), grid start")
        mf = by.get("microfit lm")
        ox = by.get("microfit optimistix-lm")
        if ref and mf:
            ratio_rows.append((f"{n:,}", f"{mf['wall'] * 1e3:.1f}",
                               f"{ox['wall'] * 1e3:.1f}" if ox else "",
                               f"{ref['wall'] * 1e3:.1f}",
                               f"{ref['wall'] / mf['wall']:.1f}x",
                               f"{ref['cpu'] / mf['cpu']:.1f}x",
                               f"{ref_a['wall'] / mf['wall']:.1f}x" if ref_a else "",
                               f"{mf['err']:.2e} / {ref['err']:.2e}", f"{mf['floor']:.1e}"))
    sections = [
        "Problem: isotropic GGX, height-correlated Smith, Schlick RGB F0 (4 free parameters), "
        "truth alpha = 0.1225, F0 = (0.95, 0.64, 0.54), pairs uniform over the hemisphere above "
        "2 degrees, 1 % log-normal noise, log loss. Timings: median of "
        f"{repeats} warm runs (microfit and scipy interleaved in every repeat; at N = 10^6 at "
        "least 3). The machine is shared: absolute times are noisy, ratios less so. "
        "'compile s' is `diagnostics['compile_time_s']` of the first (cold) call; later "
        "sizes reuse the coarse stage's executables, so their compile is smaller.",
        "",
        "## Headline: microfit `fit` (lm, defaults) against scipy lm",
        "",
        "microfit's `lm` is its own Levenberg-Marquardt on the normal equations; "
        "`optimistix-lm` is optimistix's, as the fit used it before (same data, same start).",
        "",
        markdown_table(["N", "microfit lm wall ms", "microfit optimistix-lm wall ms",
                        "scipy lm (2-point J) wall ms",
                        "speed-up (wall)", "speed-up (CPU time)",
                        "speed-up vs scipy lm, analytic J (wall)",
                        "max rel error microfit / scipy", "floor"], ratio_rows),
        "",
        f"Batched: {batch['count']:,} fits of 10^3 samples, `fit_batch` {batch['wall_batch']:.2f} s "
        f"against a scipy-lm loop {batch['wall_scipy']:.2f} s: {batch['ratio']:.1f}x (wall), "
        f"{batch['ratio_cpu']:.1f}x (CPU time).",
        "",
        "Target ([fit] issue): >= 30x faster than scipy-lm at N = 10^5 at equal or better "
        "error; >= 20x for 1,000 batched fits of 10^3 samples.",
        "",
        "## Every fit",
        "",
        sizes_table(rows),
        "",
        f"## {n_batch:,} batched fits of 10^3 samples (random truths: alpha log-uniform in "
        "[0.05, 0.5], F0 uniform in [0.04, 0.95])",
        "",
        batch_table(batch),
        "",
        f"The two solutions agree to {batch['agree_max']:.2g} standard errors at most "
        "(max over the tables both fitted).",
        "",
        f"## Where the time goes: one warm `microfit.fit` (lm) at N = {prof_n:,}",
        "",
        f"Warm wall time {prof['plain'] * 1e3:.1f} ms without timers "
        f"({prof['total'] * 1e3:.1f} ms with them; they block on every JAX result), "
        f"{prof['steps']} solver steps in all (the compile is in the table above). "
        "Each `call` is one compiled executable (grid init; coarse solves on the 2,000-sample "
        "subsample, in chunks of `CHUNK_STEPS`, per start; the refine on the whole table: "
        "for lm an lm solve that stops once the Gauss-Newton step is negligible, for the "
        "other solvers `refine_steps` Gauss-Newton steps). The geometry and data terms are "
        "computed once per table, in `prepare`.",
        "",
        profile_table(prof),
        "",
        "Cost of the pieces of one step (median of warm calls, float64; every piece works on "
        "the prepared problem (`prepare`), geometry precomputed):",
        "",
        markdown_table(["data", "N", "piece", "median wall ms", "median CPU ms"],
                       [(a, f"{b:,}", c, f"{d * 1e3:.2f}", f"{e * 1e3:.2f}")
                        for a, b, c, d, e in steps]) if steps else f"(failed: {steps_err})",
        "",
        f"What the public keywords of `microfit.fit` buy at N = {prof_n:,} (same table; "
        "median of interleaved warm runs):",
        "",
        what_if or f"(failed: {what_if_err})",
        "",
        f"## Where the time goes: `fit_batch`, {n_batch:,} tables of 10^3",
        "",
        profile_table(prof_b) if prof_b else f"(failed: {prof_b_err})",
        "",
        "One pool chunk against the same work unbatched (float64, 10^3 samples per table):",
        "",
        batch_steps or f"(failed: {batch_steps_err})",
        "",
        f"Total benchmark time {elapsed:.0f} s.",
    ]
    _write(args, "fit", "Fit time and parameter error", command, sections)


if __name__ == "__main__":
    main()
