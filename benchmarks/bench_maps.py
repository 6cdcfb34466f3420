"""Throughput of the per-texel solver (microfit.maps) against fit_batch on the same tables.

Each texel is a table of ``M`` random light/view pairs (its own geometry, as ``fit_batch``
tables have), 5 % log-normal noise, roughness log-uniform in [0.04, 0.5], F0 uniform in
[0.1, 0.9] (anisotropic: alpha_y = alpha_x times U(0.3, 1), rotation U(-1.5, 1.5)). Reported:
first call (compile + run), warm wall time (median of ``--repeat``) and process CPU time per
fit, fits/s, median relative alpha error, fraction converged / identifiable, and the
fraction of |z| < 2 of alpha (calibration of the stderr maps). Stderr maps and masks are
part of every solve.

Usage::

    python benchmarks/bench_maps.py --texels 4096 --samples 64 --batch-tables 256 \\
        --out benchmarks/results/maps.md
"""

from __future__ import annotations

import argparse
import math
import platform
import time

import jax
import numpy as np

import microfit
from microfit.maps import SolverConfig, fit_texels


def _hemisphere(rng, n):
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2]) + 0.1
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def make_tables(model, t, m, seed=0):
    """Directions ``(T, M, 3)``, noisy values ``(T, M, 3)`` and the true parameters."""
    rng = np.random.default_rng(seed)
    wi = _hemisphere(rng, t * m).reshape(t, m, 3)
    wo = _hemisphere(rng, t * m).reshape(t, m, 3)
    alpha = np.exp(rng.uniform(math.log(0.04), math.log(0.5), t))
    truth = {"f0": rng.uniform(0.1, 0.9, (t, 3))}
    if model.anisotropic:
        truth.update(alpha_x=alpha, alpha_y=alpha * rng.uniform(0.3, 1.0, t),
                     rotation=rng.uniform(-1.5, 1.5, t))
    else:
        truth["alpha"] = alpha
    with jax.enable_x64(True):
        f = np.asarray(jax.vmap(lambda p, a, b: model.eval(p, a, b))(truth, wi, wo))
    y = f * np.exp(0.05 * rng.standard_normal(f.shape))
    return wi, wo, y, truth


def _timed(fn, repeat):
    t0, c0 = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    walls, cpus = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn())
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return out, first, float(np.median(walls)), float(np.median(cpus))


def _alpha_key(model):
    return "alpha_x" if model.anisotropic else "alpha"


def bench_maps(model, dtype, wi, wo, y, truth, repeat, steps):
    config = SolverConfig(model, dtype=dtype, steps=steps)
    out, first, wall, cpu = _timed(lambda: fit_texels(y, wi, wo, config=config), repeat)
    out = jax.device_get(out)
    key = _alpha_key(model)
    rel = np.abs(out.params[key] / truth[key] - 1)
    z = (out.params[key] - truth[key]) / out.stderr[key]
    t = y.shape[0]
    return dict(engine=f"maps {dtype}", first_s=first, wall_s=wall, fits_s=t / wall,
                cpu_us=1e6 * cpu / t, err=float(np.median(rel)),
                converged=float(np.mean(out.converged)),
                identifiable=float(np.mean(out.identifiable)),
                z2=float(np.mean(np.abs(z) < 2)), n=t)


def bench_fit_batch(model, wi, wo, y, truth, n, repeat):
    tables = [microfit.MeasurementTable.from_arrays(wi[i], wo[i], y[i]) for i in range(n)]
    out, first, wall, cpu = _timed(lambda: microfit.fit_batch(tables, model), repeat)
    key = _alpha_key(model)
    rel = np.abs(np.asarray(out.params[key]) / truth[key][:n] - 1)
    z = (np.asarray(out.params[key]) - truth[key][:n]) / np.asarray(out.stderr[key])
    return dict(engine="fit_batch float64", first_s=first, wall_s=wall, fits_s=n / wall,
                cpu_us=1e6 * cpu / n, err=float(np.median(rel)),
                converged=float(np.mean(out.converged)), identifiable=float("nan"),
                z2=float(np.mean(np.abs(z) < 2)), n=n)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--texels", type=int, default=4096)
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--batch-tables", type=int, default=256,
                   help="tables given to fit_batch (0: skip it)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--models", default="iso,aniso")
    p.add_argument("--out", default=None, help="write a markdown table here")
    args = p.parse_args(argv)
    rows = []
    for kind in args.models.split(","):
        model = microfit.Model(anisotropic=(kind == "aniso"))
        wi, wo, y, truth = make_tables(model, args.texels, args.samples)
        for dtype in ("float64", "float32"):
            rows.append(dict(model=kind, **bench_maps(model, dtype, wi, wo, y, truth,
                                                      args.repeat, args.steps)))
            print(rows[-1], flush=True)
        if args.batch_tables:
            rows.append(dict(model=kind, **bench_fit_batch(model, wi, wo, y, truth,
                                                           args.batch_tables, 1)))
            print(rows[-1], flush=True)
    head = ("| model | engine | tables | first call s | warm s | fits/s | CPU us/fit | "
            "median rel alpha err | converged | identifiable | alpha abs(z) < 2 |")
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        lines.append(f"| {r['model']} | {r['engine']} | {r['n']} | {r['first_s']:.2f} | "
                     f"{r['wall_s']:.3f} | {r['fits_s']:,.0f} | {r['cpu_us']:.1f} | "
                     f"{r['err']:.2e} | {r['converged']:.3f} | {r['identifiable']:.3f} | "
                     f"{r['z2']:.3f} |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        from microfit.io.atomic import atomic_write

        meta = (f"`python benchmarks/bench_maps.py --texels {args.texels} --samples "
                f"{args.samples} --batch-tables {args.batch_tables} --repeat {args.repeat}` "
                f"on {platform.machine()} ({jax.devices()[0].platform}, "
                f"{jax.local_device_count()} device(s)), jax {jax.__version__}. "
                "Loaded machine (other sessions running): compare rows of one run only.\n\n")
        atomic_write(args.out, "# microfit.maps throughput\n\n" + meta + text + "\n",
                     force=True)


if __name__ == "__main__":
    main()
