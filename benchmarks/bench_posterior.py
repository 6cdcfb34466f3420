"""Posterior sampling: speed of the vectorised JAX log-probability, and calibration.

``speed``
    emcee, 32 walkers x 5,000 steps on a 10^4-sample brushed-aluminium table: the jitted,
    vmapped JAX log-probability of :mod:`microfit.fitting.posterior` (``vectorize=True``: one call
    per half ensemble), in float64 and float32, against a numpy log-probability called per
    walker (``vectorize=False``), built on the benchmarks' plain-numpy BRDF
    (``benchmarks/numpy_model.py``, proven equal to microfit's by tests/core/test_numpy_model.py).
    The three samplers start from the same walkers with the same random state and run side by
    side, in interleaved blocks of steps, so a shared machine's load falls on all of them
    alike; every step is timed, medians and totals are reported.

``kernels``
    One half-ensemble call (16 walkers x 10^4 samples), best of interleaved rounds: the
    machine's uncontended speed of microfit's log-probability (float64, float32; the
    parameter-independent geometry is computed once per problem, in ``internals.prepare``) and
    of numpy per walker (its geometry computed once too).

``calibration``
    Over 50 synthetic tables per case (100 in all) with known truth (different noise seeds, the same geometry),
    how often the 90 % (and 68 %) intervals contain the truth, for the posterior and for the
    Laplace intervals of the least-squares fit (value +- 1.645 / 1 stderr). Two cases:
    brushed aluminium with the table's sigma, and copper without a sigma column (the noise
    level sampled as a nuisance parameter; the Laplace covariance is then scaled by the
    residual variance).

``latency``
    ``microfit fit --posterior``'s wait after the fit on a ~10^4-row anisotropic table: the
    time to a converged chain (50 tau) for every move mixture of
    :data:`microfit.fitting.posterior.MOVES`, a first run and a second (compiled) one.

``gaussian``
    A known 3-D Gaussian (the long version of the test's): steps to convergence, tau and the
    error of the recovered moments for every move mixture.

Results are written (not asserted) to ``benchmarks/results/posterior.md``, each section with
the command that produced it::

    python -m benchmarks.bench_posterior speed
    python -m benchmarks.bench_posterior kernels
    python -m benchmarks.bench_posterior calibration
    python -m benchmarks.bench_posterior latency
    python -m benchmarks.bench_posterior gaussian
    python -m benchmarks.bench_posterior calibration --tables 10 --cases brushed   # small
    python -m benchmarks.bench_posterior speed --steps 200 --quick   # a smoke run

References
----------
J. Goodman, J. Weare, Comm. App. Math. Comp. Sci. 5(1), 2010; D. Foreman-Mackey et al.,
PASP 125, 306, 2013 (emcee).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import emcee  # noqa: E402
import numpy as np  # noqa: E402

import microfit  # noqa: E402
from data_synth.generate import synthesize  # noqa: E402
from microfit import MeasurementTable, Model  # noqa: E402
from microfit.fitting import internals  # noqa: E402
from microfit.fitting import posterior as P  # noqa: E402
from microfit.fitting.lsq import ConvergenceWarning  # noqa: E402

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "posterior.md"

_spec = importlib.util.spec_from_file_location("numpy_model", HERE / "numpy_model.py")
numpy_model = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(numpy_model)


# ---------------------------------------------------------------------- numpy baseline
class NumpyLogProb:
    """The posterior of :mod:`microfit.fitting.posterior` in numpy, for one walker per call.

    The same BRDF (``numpy_model.NumpyBRDF``, geometry precomputed once), the same data
    (the residual scale, log floor and data of the JAX problem, as numpy arrays), the same
    Gaussian log-likelihood of the log residuals and the same hard bounds; ``-inf`` outside.
    """

    def __init__(self, problem, table):
        m = problem.model
        if not (m.ndf == "ggx" and m.masking == "smith-correlated" and m.fresnel == "schlick"
                and not m.diffuse and problem.likelihood == "gaussian"
                and problem.loss == "log" and not problem.nuisance and not problem.fixed):
            raise NotImplementedError("the numpy baseline covers the benchmarked configuration")
        self.brdf = numpy_model.NumpyBRDF("ggx", anisotropic=m.anisotropic)
        self.geom = self.brdf.geometry(table.wi, table.wo)
        # numpy takes y and eps of the prepared problem and computes its own log data;
        # scale may be a scalar per channel.
        data = problem.data
        y, eps, scale = data.y, data.eps, data.scale
        self.eps = np.asarray(eps, np.float64)
        self.log_y = [np.log(np.asarray(yc, np.float64) + e) for yc, e in zip(y, self.eps)]
        self.scale = [np.asarray(s, np.float64) for s in scale]
        self.lo, self.hi, self.ordered = problem.lo, problem.hi, problem.ordered
        self.names = problem.layout.names
        self.calls = 0

    def __call__(self, theta):
        self.calls += 1
        if np.any(theta < self.lo) or np.any(theta > self.hi) or (
                self.ordered is not None and theta[self.ordered[0]] < theta[self.ordered[1]]):
            return -np.inf
        if self.brdf.anisotropic:
            params = {"alpha_x": theta[0], "alpha_y": theta[1], "rotation": theta[2],
                      "f0": theta[3:]}
        else:
            params = {"alpha": theta[0], "f0": theta[1:]}
        f = self.brdf.eval_channels(params, self.geom)
        total = 0.0
        for c in range(len(f)):
            r = (np.log(f[c] + self.eps[c]) - self.log_y[c]) * self.scale[c]
            total += float(r @ r)
        out = -0.5 * total
        return out if math.isfinite(out) else -np.inf


# ---------------------------------------------------------------------- speed
def speed(args):
    walkers, steps, samples = args.walkers, args.steps, args.samples
    synth = synthesize("brushed-aluminium", geometry="random", samples=samples,
                       noise="lognormal:sigma=0.03", seed=0)
    table = MeasurementTable.from_arrays(synth.wi, synth.wo, synth.values, sigma=synth.sigma)
    model = Model(anisotropic=True)
    result = microfit.fit(table, model)
    fixed = {}
    problems = {dt: internals.build_target(table, model, result, "log", fixed, None, None,
                                          None, 4.0, None, dt) for dt in ("float64", "float32")}
    batch = (walkers + 1) // 2
    t0 = time.perf_counter()
    jax_lp = {dt: internals.batched(p, batch) for dt, p in problems.items()}
    compile_s = time.perf_counter() - t0
    np_lp = NumpyLogProb(problems["float64"], table)

    rng = np.random.default_rng(1)
    p0, lp0 = internals.initial_positions(problems["float64"], result, walkers, rng,
                                          jax_lp["float64"], 1.0)
    # Agreement of the three log-probabilities on the starting walkers.
    ref = jax_lp["float64"](p0)
    err_np = float(np.max(np.abs(np.array([np_lp(p) for p in p0]) - ref)))
    d32 = jax_lp["float32"](p0) - ref
    err_32 = float(np.max(np.abs(d32)))
    err_32_diff = float(np.max(np.abs(d32 - d32.mean())))
    spread = float(np.ptp(ref))

    rs = np.random.RandomState(2).get_state()
    runs = {
        "jax-float64": emcee.EnsembleSampler(walkers, p0.shape[1], jax_lp["float64"],
                                             vectorize=True),
        "jax-float32": emcee.EnsembleSampler(walkers, p0.shape[1], jax_lp["float32"],
                                             vectorize=True),
        "numpy": emcee.EnsembleSampler(walkers, p0.shape[1], np_lp, vectorize=False),
    }
    if args.quick:
        runs.pop("jax-float32")
    gens = {k: s.sample(emcee.State(p0, log_prob=lp0, random_state=rs), iterations=steps,
                        store=True) for k, s in runs.items()}
    times = {k: [] for k in runs}
    for lp in jax_lp.values():
        lp.calls = 0
    np_lp.calls = 0
    block = args.block
    t_start = time.perf_counter()
    for start in range(0, steps, block):
        for name, gen in gens.items():
            for _ in range(min(block, steps - start)):
                t = time.perf_counter()
                next(gen)
                times[name].append(time.perf_counter() - t)
        if args.verbose:
            done = start + block
            print(f"{done}/{steps} steps, {time.perf_counter() - t_start:.0f} s", flush=True)
    calls = {"jax-float64": jax_lp["float64"].calls, "jax-float32": jax_lp["float32"].calls,
             "numpy": np_lp.calls}
    chains = {k: s.get_chain() for k, s in runs.items()}
    same = np.all(chains["jax-float64"] == chains["numpy"], axis=(1, 2))
    identical_steps = int(np.argmin(same)) if not np.all(same) else steps

    # float32 against float64 on the posterior itself: the float32 posterior is the float64
    # one reweighted by w = exp(lp32 - lp64); the shift of each posterior mean it causes is
    # the weighted mean minus the mean, here in posterior standard deviations.
    flat = chains["jax-float64"][steps // 4 :].reshape(-1, p0.shape[1])
    flat = flat[np.random.default_rng(3).choice(len(flat), min(4000, len(flat)), replace=False)]
    delta = jax_lp["float32"](flat) - jax_lp["float64"](flat)
    w = np.exp(delta - delta.max())
    w /= w.sum()
    shift = np.abs(w @ flat - flat.mean(axis=0)) / flat.std(axis=0)
    sd_delta = float(np.std(delta))

    rows = []
    base_total = float(np.sum(times["numpy"]))
    base_median = float(np.median(times["numpy"]))
    base_fast = float(np.quantile(times["numpy"], 0.1))
    for name in runs:
        total, median = float(np.sum(times[name])), float(np.median(times[name]))
        fast = float(np.quantile(times[name], 0.1))
        rows.append((name, total, median * 1e3, fast * 1e3, base_total / total,
                     base_median / median, base_fast / fast,
                     float(np.mean(runs[name].acceptance_fraction))))
    lines = [
        f"Table: brushed aluminium (anisotropic GGX, height-correlated Smith, Schlick), "
        f"{table.n_samples} random direction pairs, 3 channels, log-normal noise 3 % with its "
        f"sigma column; {len(result.covariance_names)} free parameters "
        f"({', '.join(result.covariance_names)}).",
        f"emcee {emcee.__version__}: {walkers} walkers x {steps} steps, the same initial "
        f"walkers and random state for every sampler, interleaved in blocks of {block} steps.",
        "",
        "| log-probability | total (s) | median per step (ms) | 10 % quantile per step (ms) | "
        "speed-up (total) | speed-up (median) | speed-up (10 % quantile) | acceptance |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, total, median, fast, su_total, su_median, su_fast, acc in rows:
        lines.append(f"| {name} | {total:.1f} | {median:.2f} | {fast:.2f} | {su_total:.1f}x | "
                     f"{su_median:.1f}x | {su_fast:.1f}x | {acc:.3f} |")
    lines += [
        "",
        "- log-probability calls: " + ", ".join(f"{k} {v}" for k, v in calls.items()
                                                 if k in runs)
        + f" (JAX: one per half ensemble, {batch} walkers each, plus none for the start; "
          "numpy: one per walker).",
        f"- Agreement on the {walkers} starting walkers (log-probabilities spread over "
        f"{spread:.1f}): numpy vs JAX float64 max |difference| {err_np:.2e}; JAX float32 vs "
        f"float64 {err_32:.2e} (after removing the common offset: {err_32_diff:.2e}).",
        f"- The numpy and JAX float64 chains are identical for the first {identical_steps} "
        "steps (same proposals, same accept decisions: the same computation).",
        f"- float32 against float64 on {len(flat)} posterior samples: the log-probabilities "
        f"differ by {sd_delta:.1e} (standard deviation over the samples, the common offset "
        f"removed); reweighting the float64 posterior by that difference moves the posterior "
        f"means by at most {shift.max():.1e} posterior standard deviations "
        f"({', '.join(f'{lab} {v:.0e}' for lab, v in zip(result.covariance_names, shift))}).",
        f"- One-time compilation of the two JAX log-probabilities: {compile_s:.1f} s "
        "(not in the totals).",
        "- The 10 % quantile of the step times approximates the steps that ran without "
        "contention on the shared machine (the load average is given above); JAX uses both "
        "cores and suffers more from contention than the single-threaded numpy baseline.",
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------------- kernels
def kernels(args):
    """Per-call time of one half-ensemble evaluation (16 walkers x 10^4 samples), best of
    interleaved rounds (the machine's uncontended speed), and numpy per walker x 16."""
    synth = synthesize("brushed-aluminium", geometry="random", samples=args.samples,
                       noise="lognormal:sigma=0.03", seed=0)
    table = MeasurementTable.from_arrays(synth.wi, synth.wo, synth.values, sigma=synth.sigma)
    model = Model(anisotropic=True)
    result = microfit.fit(table, model)
    batch = 16
    problems = {dt: internals.build_target(table, model, result, "log", {}, None, None, None,
                                          4.0, None, dt) for dt in ("float64", "float32")}
    rng = np.random.default_rng(1)
    theta, _ = internals.initial_positions(problems["float64"], result, batch, rng,
                                           internals.batched(problems["float64"], batch), 1.0)
    calls = {f"microfit {dt}": internals.batched(p, batch) for dt, p in problems.items()}
    np_lp = NumpyLogProb(problems["float64"], table)
    calls["numpy, 16 calls of one walker"] = lambda th: np.array([np_lp(t) for t in th])
    ref = calls["microfit float64"](theta)
    check = {k: float(np.max(np.abs(f(theta) - ref))) for k, f in calls.items()}
    best = {k: np.inf for k in calls}
    for _ in range(args.rounds):
        for k, f in calls.items():
            t0 = time.perf_counter()
            for _ in range(args.calls):
                f(theta)
            best[k] = min(best[k], (time.perf_counter() - t0) / args.calls)
    base = best["numpy, 16 calls of one walker"]
    lines = [f"One half-ensemble log-probability call: {batch} walkers x {table.n_samples} "
             f"samples x 3 channels; best of {args.rounds} interleaved rounds of "
             f"{args.calls} calls.", "",
             "| log-probability | ms per call | vs numpy | max abs difference from "
             "microfit float64 |", "|---|---|---|---|"]
    for k in calls:
        lines.append(f"| {k} | {best[k] * 1e3:.2f} | {base / best[k]:.1f}x | {check[k]:.1e} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------- calibration
CASES = {
    "brushed": dict(material="brushed-aluminium", model=Model(anisotropic=True), samples=600,
                    geometry_options=dict(theta_i=[15.0, 30.0, 45.0, 60.0],
                                          phi_i=[0.0, 45.0, 90.0, 135.0]),
                    sigma=True, names=("alpha_x", "alpha_y", "rotation", "f0")),
    "copper-nuisance": dict(material="copper", model=Model(), samples=400,
                            geometry_options=None, sigma=False, names=("alpha", "f0")),
}


def _labels(name, value):
    value = np.atleast_1d(value)
    return [f"{name}[{i}]" for i in range(value.size)] if value.size > 1 else [name]


def calibration_case(case, tables, walkers, steps, verbose, moves="laplace-de"):
    spec = CASES[case]
    rows = {}  # label -> list of (post90, lap90, post68, lap68, width ratio)
    conv, taus, nsteps, walls = [], [], [], []
    for seed in range(tables):
        synth = synthesize(spec["material"], geometry="goniometer", samples=spec["samples"],
                           geometry_options=spec["geometry_options"],
                           noise="lognormal:sigma=0.03", seed=1000 + seed)
        table = MeasurementTable.from_arrays(synth.wi, synth.wo, synth.values,
                                             sigma=synth.sigma if spec["sigma"] else None)
        truth = synth.truth.params
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            result = microfit.fit(table, spec["model"])
            post = P.sample_posterior(table, spec["model"], result, walkers=walkers,
                                      steps=steps, seed=seed, progress=False, moves=moves)
        walls.append(time.perf_counter() - t0)
        conv.append(post.converged)
        taus.append(post.diagnostics["tau_max"])
        nsteps.append(post.diagnostics["n_steps"])
        for name in spec["names"]:
            t = np.atleast_1d(np.asarray(truth[name], float))
            if name == "rotation":  # pi-periodic: the copy of the truth next to the fit
                t = t + math.pi * np.round((result.params[name] - t) / math.pi)
            v = np.atleast_1d(result.params[name])
            e = np.atleast_1d(result.stderr[name])
            s = post.summary[name]
            q = {k: np.atleast_1d(s[k]) for k in ("q05", "q16", "q84", "q95", "std")}
            for i, label in enumerate(_labels(name, v)):
                rows.setdefault(label, []).append((
                    q["q05"][i] <= t[i] <= q["q95"][i],
                    abs(v[i] - t[i]) <= 1.6449 * e[i],
                    q["q16"][i] <= t[i] <= q["q84"][i],
                    abs(v[i] - t[i]) <= e[i],
                    q["std"][i] / e[i],
                ))
        if verbose:
            print(f"{case} table {seed + 1}/{tables}: converged {post.converged}, "
                  f"{post.diagnostics['n_steps']} steps, {walls[-1]:.1f} s", flush=True)
    lines = [
        "| parameter | posterior 90 % | Laplace 90 % | posterior 68 % | Laplace 68 % | "
        "posterior sd / Laplace sd (median) |",
        "|---|---|---|---|---|---|",
    ]
    allv = np.array([r for rs in rows.values() for r in rs], dtype=float)
    for label, rs in list(rows.items()) + [("all", None)]:
        a = allv if rs is None else np.array(rs, dtype=float)
        lines.append(f"| {label} | {a[:, 0].mean():.1%} | {a[:, 1].mean():.1%} | "
                     f"{a[:, 2].mean():.1%} | {a[:, 3].mean():.1%} | {np.median(a[:, 4]):.3f} |")
    n = len(allv)
    half = 1.96 * math.sqrt(0.9 * 0.1 / n)
    return allv, "\n".join(lines), (
        f"{tables} tables, {n} (parameter, table) pairs; a perfectly calibrated 90 % interval "
        f"covers 90 % +- {half:.1%} (95 % binomial range if the pairs were independent; pairs "
        f"of one table are correlated, so the true range is wider). Chains converged "
        f"(> 50 tau): {np.mean(conv):.0%}; max tau median {np.median(taus):.0f} steps; "
        f"steps median {np.median(nsteps):.0f}; fit + posterior {np.median(walls):.1f} s "
        "per table (median)."
    )


def calibration(args):
    out = []
    total = []
    for case in args.cases:
        spec = CASES[case]
        allv, table_md, note = calibration_case(case, args.tables, args.walkers, args.steps,
                                                args.verbose, args.moves)
        total.append(allv)
        what = ("brushed aluminium (anisotropic: alpha_x, alpha_y, rotation, F0 x 3), "
                f"goniometer of 16 incidences, ~{spec['samples']} samples, log-normal noise "
                "3 %, the table's sigma" if case == "brushed" else
                f"copper (isotropic: alpha, F0 x 3), goniometer, ~{spec['samples']} samples, "
                "log-normal noise 3 %, no sigma column: the noise level is a nuisance "
                "parameter of the posterior (Jeffreys prior); the Laplace covariance is scaled "
                "by the residual variance")
        out += [f"### {case}: {what}", "", table_md, "", note, ""]
    allv = np.concatenate(total)
    out.insert(0, f"Moves: `{args.moves}`.\n")
    out.append(f"Over {'both cases' if len(args.cases) > 1 else 'the case'}: posterior 90 % coverage {allv[:, 0].mean():.1%}, Laplace "
               f"{allv[:, 1].mean():.1%} ({len(allv)} pairs); the target band is 80-97 %.")
    return "\n".join(out)


# ---------------------------------------------------------------------- latency
def latency(args):
    """``microfit fit --posterior``'s wait after the fit, on a ~10^4-row anisotropic table:
    per moves, a first run (compiling the log-probability) and a second one (another seed;
    what a warm process pays), to a converged chain (50 tau)."""
    synth = synthesize("brushed-aluminium", geometry="goniometer", samples=args.samples,
                       noise="lognormal:sigma=0.03", seed=2)
    table = MeasurementTable.from_arrays(synth.wi, synth.wo, synth.values, sigma=synth.sigma)
    model = Model(anisotropic=True)
    t0 = time.perf_counter()
    result = microfit.fit(table, model)
    fit_s = time.perf_counter() - t0
    lines = [f"Table: brushed aluminium, goniometer, {table.n_samples} rows, log-normal noise "
             f"3 % with its sigma; {len(result.covariance_names)} free parameters; fit "
             f"{fit_s:.1f} s (first, compiling). {args.walkers} walkers (the CLI's default), "
             "step cap 5,000, convergence: chain longer than 50 tau, checked every 50 steps.",
             "", "| moves | dtype | first run (s) | second run (s) | steps | tau max | "
             "converged | acceptance | log-prob (s, 2nd) |", "|---|---|---|---|---|---|---|---|---|"]
    for moves in args.moves:
        walls, post = [], None
        for seed in (1, 2):
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                post = P.sample_posterior(table, model, result, walkers=args.walkers,
                                          steps=5000, seed=seed, progress=False, moves=moves)
            walls.append(time.perf_counter() - t0)
        d = post.diagnostics
        lines.append(f"| {moves} | {d['dtype']} | {walls[0]:.2f} | {walls[1]:.2f} | "
                     f"{d['n_steps']} | {d['tau_max']:.1f} | {d['converged']} | "
                     f"{d['acceptance_fraction']:.2f} | {d['log_prob_s']:.2f} |")
        if args.verbose:
            print(lines[-1], flush=True)
    lines += ["", "Second run: the log-probability already compiled, as in a process whose "
              "persistent executable cache is warm (loading it costs ~0.1 s)."]
    return "\n".join(lines)


# ---------------------------------------------------------------------- gaussian
def gaussian(args):
    """A 3-D Gaussian with known moments (sd over 2.3 decades, correlations 0.6 and -0.4),
    32 walkers, every moves; ``laplace-de`` gets a deliberately wrong approximation (centre
    off by half an sd, covariance 1.5x) that Metropolis-Hastings must correct."""
    import jax.numpy as jnp

    mean = np.array([1.0, -2.0, 0.5])
    sd = np.array([0.5, 2.0, 0.01])
    corr = np.array([[1.0, 0.6, 0.0], [0.6, 1.0, -0.4], [0.0, -0.4, 1.0]])
    cov = corr * np.outer(sd, sd)
    prec = np.linalg.inv(cov)

    @jax.jit
    def log_gauss(theta, m, p):
        return jax.vmap(lambda t: -0.5 * (t - m) @ p @ (t - m))(theta)

    with jax.enable_x64(True):
        dyn = (jnp.asarray(mean), jnp.asarray(prec))
        compiled = internals.compile_log_prob(log_gauss, {}, jnp.zeros((16, 3)), *dyn)
    approx = internals.Laplace(mean + 0.5 * sd, np.linalg.cholesky(1.5 * cov))
    lines = [f"Step cap {args.steps}; 32 walkers; converged = longer than 50 tau.", "",
             "| moves | steps | tau max | converged | max mean error (sd) | "
             "max sd error | max corr error |", "|---|---|---|---|---|---|---|"]
    for moves in args.moves:
        lp = internals.BatchedLogProb(compiled, dyn, 16, jnp.float64)
        rng = np.random.default_rng(3)
        start = lambda: (mean + 0.1 * sd * rng.standard_normal((32, 3)), None)  # noqa: E731
        settings = internals.RunSettings(walkers=32, steps=args.steps, seed=2, progress=False,
                                         chain_path=None, tau_factor=50.0, check_every=50,
                                         save_every=1e9, moves=moves)
        run = internals.run_ensemble(lp, start, ("a", "b", "c"), settings, {}, approx=approx)
        flat = internals.reduce_run(run, ("a", "b", "c"), 50.0, None).flat
        lines.append(
            f"| {moves} | {run.n} | {np.max(run.tau):.1f} | {run.converged} | "
            f"{np.max(np.abs(flat.mean(axis=0) - mean) / sd):.3f} | "
            f"{np.max(np.abs(flat.std(axis=0) / sd - 1)):.3f} | "
            f"{np.max(np.abs(np.corrcoef(flat.T) - corr)):.3f} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------- results file
def _machine():
    return (f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
            f"jax {jax.__version__}, numpy {np.__version__}, emcee {emcee.__version__}; "
            f"load average at the start {os.getloadavg()[0]:.1f}")


def _write_section(name, text, command, elapsed):
    from microfit.io.atomic import atomic_write

    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    doc = RESULTS.read_text() if RESULTS.exists() else (
        "# Posterior sampling: speed and calibration\n\n"
        "Written by `benchmarks/bench_posterior.py` (results, not assertions; the tests assert "
        "a fast version of the calibration).\n\n<!-- speed -->\n<!-- /speed -->\n\n"
        "<!-- kernels -->\n<!-- /kernels -->\n\n"
        "<!-- calibration -->\n<!-- /calibration -->\n")
    body = (f"<!-- {name} -->\n## {name.capitalize()}\n\nCommand: `{command}` "
            f"({elapsed:.0f} s)\n\nMachine: {_machine()}\n\n{text}\n<!-- /{name} -->")
    start, end = doc.find(f"<!-- {name} -->"), doc.find(f"<!-- /{name} -->")
    if start < 0 or end < 0:
        doc = doc.rstrip("\n") + "\n\n" + body + "\n"
    else:
        doc = doc[:start] + body + doc[end + len(f"<!-- /{name} -->"):]
    atomic_write(RESULTS, doc, force=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    s = sub.add_parser("speed", help="JAX vectorised vs numpy per-walker log-probability")
    s.add_argument("--walkers", type=int, default=32)
    s.add_argument("--steps", type=int, default=5000)
    s.add_argument("--samples", type=int, default=10_000)
    s.add_argument("--block", type=int, default=50, help="steps per interleaved block")
    s.add_argument("--quick", action="store_true", help="skip float32 (a smoke run)")
    k = sub.add_parser("kernels", help="one half-ensemble call, best of interleaved rounds")
    k.add_argument("--samples", type=int, default=10_000)
    k.add_argument("--rounds", type=int, default=15)
    k.add_argument("--calls", type=int, default=20)
    c = sub.add_parser("calibration", help="coverage of the 90 % intervals over many tables")
    c.add_argument("--tables", type=int, default=50)
    c.add_argument("--walkers", type=int, default=32)
    c.add_argument("--steps", type=int, default=6000, help="step cap per chain")
    c.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    c.add_argument("--moves", default="laplace-de", choices=P.MOVES)
    la = sub.add_parser("latency", help="time to a converged chain after the fit, per moves")
    la.add_argument("--samples", type=int, default=10_500, help="goniometer samples asked "
                    "(about 10^4 rows remain above the horizon)")
    la.add_argument("--walkers", type=int, default=32)
    la.add_argument("--moves", nargs="+", default=list(P.MOVES), choices=P.MOVES)
    g = sub.add_parser("gaussian", help="a known 3-D Gaussian target, moments per moves")
    g.add_argument("--steps", type=int, default=6000, help="step cap")
    g.add_argument("--moves", nargs="+", default=list(P.MOVES), choices=P.MOVES)
    for p in (s, k, c, la, g):
        p.add_argument("--no-write", action="store_true", help="print, do not write results")
        p.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    command = "python -m benchmarks.bench_posterior " + " ".join(
        a for a in (argv if argv is not None else sys.argv[1:]) if a not in ("-v", "--verbose"))
    t0 = time.perf_counter()
    text = {"speed": speed, "kernels": kernels, "calibration": calibration,
            "latency": latency, "gaussian": gaussian}[args.what](args)
    elapsed = time.perf_counter() - t0
    print(text)
    if not args.no_write:
        _write_section(args.what, text, command, elapsed)
        print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
