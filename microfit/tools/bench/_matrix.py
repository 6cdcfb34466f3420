"""The fit matrix of ``microfit bench``: configurations, synthetic tables, one row per config.

See :mod:`microfit.tools.bench` for what a row measures.
"""

from __future__ import annotations

import math
import statistics
import time
import warnings

import numpy as np

from data_synth.noise import LogNormal
from microfit.frames import uniform_hemisphere
from microfit.params import parse_label

from ..stress import canonical_truth

__all__ = ["NOISE_SIGMA", "RGB", "DEFAULT", "MODELS", "POSTERIOR_STEPS", "config",
           "default_matrix", "quick_matrix", "config_label", "model_of", "make_table",
           "param_errors", "bench_config", "bench_baseline"]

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


def config(**changes):
    c = dict(DEFAULT)
    c.update(changes)
    return c


def default_matrix(max_n=1_000_000):
    """The full one-factor-at-a-time matrix (see the module docstring)."""
    rows = [config()]
    rows += [config(solver=s) for s in ("optimistix-lm", "gauss-newton", "dogleg", "bfgs")]
    rows += [config(dtype="float32")]
    for n in (1_000, 100_000, 1_000_000):
        if n <= max_n:
            rows += [config(n=n), config(n=n, coarse=None)]
    rows += [config(n=100_000, dtype="float32")] if max_n >= 100_000 else []
    rows += [config(loss=loss) for loss in ("relative", "cosine", "robust")]
    rows += [config(model=m) for m in ("aniso", "diffuse", "multiscatter")]
    rows += [config(starts=1), config(coarse=None)]
    rows += [config(method="posterior"), config(method="posterior", dtype="float32")]
    return dedupe(rows)


def quick_matrix():
    """About a minute: the default, a second solver, single start, coarse-to-fine off."""
    base = dict(n=2_000, coarse=500)
    return dedupe([config(**base), config(**dict(base, solver="gauss-newton")),
                    config(**dict(base, starts=1)), config(**dict(base, coarse=None))])


def dedupe(rows):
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


def model_of(name):
    from microfit.model import Model

    return Model(**MODELS[name][0])


def make_table(model_name, n, seed):
    """``(MeasurementTable, truth)``: the model in float64 on random pairs, log-normal noise."""
    import jax

    from microfit.data import MeasurementTable

    model = model_of(model_name)
    truth = dict(MODELS[model_name][1])
    rng = np.random.default_rng(seed)
    wi, wo = uniform_hemisphere(n, rng), uniform_hemisphere(n, rng)
    with jax.enable_x64(True):
        f = np.asarray(model.eval(model.params(**truth, dtype=jax.numpy.float64), wi, wo))
    y, _ = LogNormal(NOISE_SIGMA).apply(f, wi, wo, rng)
    return MeasurementTable.from_arrays(wi, wo, y), truth


def param_errors(result, model, truth):
    """``(max relative error, max error in standard errors)`` over the free entries."""
    t = canonical_truth(model, truth)
    se = np.sqrt(np.clip(np.diag(result.covariance), 0, None))
    rel, in_se = 0.0, 0.0
    for i, label in enumerate(result.covariance_names):
        entry = parse_label(label)
        name, k = entry.name, entry.position
        v = np.atleast_1d(result.params[name])[k]
        tv = np.atleast_1d(t[name])
        tv = float(tv[min(k, tv.size - 1)])
        err = abs(float(v) - tv)
        if name == "rotation":
            err = abs((float(v) - tv + math.pi / 2) % math.pi - math.pi / 2)
            rel = max(rel, err / math.pi)
        else:
            rel = max(rel, err / max(abs(tv), 1e-12))
        if np.isfinite(se[i]) and se[i] > 0:
            in_se = max(in_se, err / se[i])
    return rel, in_se


#: emcee steps (32 walkers) of a ``method="posterior"`` row; its parameters are the
#: posterior medians, its standard errors the posterior standard deviations.
POSTERIOR_STEPS = 1000


class PosteriorRow:
    """A posterior seen through the attributes the bench reads from a FitResult."""

    def __init__(self, lsq_result, post):
        from microfit.fitting.diagnostics import FitDiagnostics

        self.covariance_names = lsq_result.covariance_names
        self.params = dict(lsq_result.params)
        sd = []
        for label in self.covariance_names:
            entry = parse_label(label)
            name, k = entry.name, entry.position
            stats = post.summary[name]
            self.params[name] = np.atleast_1d(np.asarray(stats["median"], float))
            sd.append(float(np.atleast_1d(np.asarray(stats["std"], float))[k]))
        for name in self.params:
            if np.size(self.params[name]) == 1 and np.ndim(lsq_result.params[name]) == 0:
                self.params[name] = float(np.atleast_1d(self.params[name])[0])
        self.covariance = np.diag(np.square(sd))
        self.diagnostics = FitDiagnostics.from_dict(dict(
            lsq_result.diagnostics, converged=bool(post.converged), steps=POSTERIOR_STEPS))


def fit_config(table, model, c):
    from microfit.fitting import fit

    kw = dict(loss=c["loss"], solver=c["solver"], dtype=c["dtype"], starts=c["starts"],
              coarse=c["coarse"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = fit(table, model, **kw)
        if c.get("method", "lsq") == "posterior":
            from microfit.fitting import sample_posterior

            post = sample_posterior(table, model, fit_result=res, walkers=32,
                                    steps=POSTERIOR_STEPS, seed=0, progress=False,
                                    dtype=c["dtype"])
            return PosteriorRow(res, post)
        return res


def bench_config(c, seeds, log=lambda m: None, repeats=3):
    """One row: warm (compile) on seed 0, then the fits on ``seeds``, each timed as the
    median of ``repeats`` runs (a single run of a 10 ms fit is too noisy to rank)."""
    model = model_of(c["model"])
    table, truth = make_table(c["model"], c["n"], 0)
    t0 = time.perf_counter()
    try:
        warm = fit_config(table, model, c)
    except Exception as exc:
        return dict(c, label=config_label(c), error=f"{type(exc).__name__}: {exc}")
    cold = time.perf_counter() - t0
    walls, rels, ses, rms, conv, steps = [], [], [], [], 0, []
    for seed in seeds:
        table, truth = make_table(c["model"], c["n"], 1000 + seed)
        times = []
        for _ in range(max(1, repeats)):
            t0 = time.perf_counter()
            res = fit_config(table, model, c)
            times.append(time.perf_counter() - t0)
        walls.append(statistics.median(times))
        rel, in_se = param_errors(res, model, truth)
        rels.append(rel)
        ses.append(in_se)
        rms.append(res.diagnostics.residual_rms)
        steps.append(res.diagnostics.steps)
        conv += bool(res.diagnostics.converged)
    row = dict(c, label=config_label(c), seeds=len(seeds),
               compile_s=float(warm.diagnostics.compile_time_s), cold_s=cold,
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
