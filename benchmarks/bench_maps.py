"""Throughput of the per-texel solver (microfit.maps), fit_batch and a scipy loop, same tables.

Each texel is a table of ``M`` random light/view pairs (its own geometry, as ``fit_batch``
tables have), 5 % log-normal noise, roughness log-uniform in [0.04, 0.5], F0 uniform in
[0.1, 0.9] (anisotropic: alpha_y = alpha_x times U(0.3, 1), rotation U(-1.5, 1.5)). Reported:
first call (compile + run), warm wall time (median of ``--repeat``) and process CPU time per
fit, fits/s, median relative alpha error, fraction converged / identifiable, and the
fraction of |z| < 2 of alpha (calibration of the stderr maps). Stderr maps and masks are
part of every solve. The engines, all warm and on the first tables of the same set:

* ``maps float64`` / ``maps float32``: :func:`microfit.maps.fit_texels` on ``--texels``;
* ``fit_batch general``: ``microfit.fit_batch(..., engine="general")`` (the engine of
  before this session) on ``--batch-tables``, its per-table results included;
* ``fit_batch auto``: ``microfit.fit_batch`` as it runs by default (the texel engine, the
  tables it leaves unconverged refitted by the general engine), per-table results
  (``results()``) included, float64 (its default) and float32;
* ``scipy loop``: ``scipy.optimize.least_squares(method="lm")`` per table on the same log
  residual (numpy model of ``benchmarks/numpy_model.py``, exact Jacobian), from a 5-value
  roughness grid start of its own (timed), stderr from ``s^2 (J^T J)^{-1}`` at the
  solution; on ``--scipy-tables`` tables (fits/s is tables over their wall time).

Two more modes, for the claims about captures (each writes a synthetic capture with
``data-synth capture`` into a temporary folder and runs the ``microfit fit-maps`` command):

* ``--memory 128,256,512``: peak RSS of ``fit-maps`` (isotropic, float32) per capture size,
  to extrapolate to 2048 x 2048 x 32 images;
* ``--kill SIZE``: a run killed with SIGKILL once a third of its tiles are checkpointed,
  then the same command again; its maps compared byte for byte with an uninterrupted run.

Usage::

    python -m benchmarks.bench_maps --texels 4096 --samples 64 --batch-tables 1000 \\
        --scipy-tables 256 --out benchmarks/results/maps.md   # its later sections are kept
    python -m benchmarks.bench_maps --memory 128,256,512 --kill 512
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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


#: Tables over which every row's median error is also given (the scipy loop's subset).
COMMON = {"n": 256}


def bench_maps(model, dtype, wi, wo, y, truth, repeat, steps):
    config = SolverConfig(model, dtype=dtype, steps=steps)
    out, first, wall, cpu = _timed(lambda: fit_texels(y, wi, wo, config=config), repeat)
    out = jax.device_get(out)
    return _row(f"maps {dtype}", out.params, out.stderr, out.converged,
                float(np.mean(out.identifiable)), truth, model, y.shape[0], first, wall, cpu)


def _row(engine, out_params, out_stderr, converged, identifiable, truth, model, n, first,
         wall, cpu):
    key = _alpha_key(model)
    est, se = np.asarray(out_params[key]), np.asarray(out_stderr[key])
    rel = np.abs(est / truth[key][:n] - 1)
    z = (est - truth[key][:n]) / se
    return dict(engine=engine, first_s=first, wall_s=wall, fits_s=n / wall,
                cpu_us=1e6 * cpu / n, err=float(np.median(rel)),
                err_common=float(np.median(rel[:COMMON["n"]])),
                converged=float(np.mean(converged)), identifiable=identifiable,
                z2=float(np.mean(np.abs(z) < 2)), n=n)


def bench_fit_batch(model, wi, wo, y, truth, n, repeat, engine="general", dtype="float64"):
    """``microfit.fit_batch`` on the first ``n`` tables, its per-table results included."""
    tables = [microfit.MeasurementTable.from_arrays(wi[i], wo[i], y[i]) for i in range(n)]

    def run():
        out = microfit.fit_batch(tables, model, engine=engine, dtype=dtype)
        out.results()
        return out

    out, first, wall, cpu = _timed(run, repeat)
    label = f"fit_batch {engine} {dtype}"
    if engine == "auto":
        label += f" ({out.diagnostics['engine']}, {out.diagnostics.get('refitted', 0)} refitted)"
    return _row(label, out.params, out.stderr, out.converged, float("nan"), truth, model, n,
                first, wall, cpu)


#: Roughness values of the scipy loop's grid start, and the anisotropic shapes
#: ``(alpha_x / alpha_y, rotation)`` tried at each (as microfit.maps' shared grid).
SCIPY_GRID = (0.01, 0.03, 0.08, 0.2, 0.5)
SCIPY_SHAPES = ((1.0, 0.0), (3.0, 0.0), (3.0, math.pi / 4), (3.0, math.pi / 2),
                (3.0, -math.pi / 4))


def _grid_starts(anisotropic):
    for a in SCIPY_GRID:
        if not anisotropic:
            yield {"alpha": a}
            continue
        for ratio, rot in SCIPY_SHAPES:
            r = math.sqrt(ratio)
            yield {"alpha_x": min(a * r, 1.0), "alpha_y": a / r, "rotation": rot}


def _scipy_fit(problem, n_channels, anisotropic):
    """One table: the best grid start by residual norm, scipy's LM, the Laplace stderr."""
    from scipy.optimize import least_squares

    best = None
    for start in _grid_starts(anisotropic):
        start["f0"] = np.full(n_channels, 0.5)
        x0 = problem.to_x(start)
        r = problem.residual(x0)
        cost = float(r @ r) if np.all(np.isfinite(r)) else np.inf
        if best is None or cost < best[0]:
            best = (cost, x0)
    sol = least_squares(problem.residual, best[1], jac=problem.jacobian, method="lm")
    jac = sol.jac
    dof = max(jac.shape[0] - jac.shape[1], 1)
    s2 = float(sol.fun @ sol.fun) / dof
    with np.errstate(invalid="ignore"):
        try:
            cov = np.linalg.inv(jac.T @ jac) * s2
            se_x = np.sqrt(np.clip(np.diag(cov), 0, None))
        except np.linalg.LinAlgError:
            se_x = np.full(jac.shape[1], np.nan)
    params = problem.params(sol.x)
    # x = (log alpha..., rotation, f0...): the stderr of alpha = alpha se(log alpha).
    if not anisotropic:
        return params["alpha"], params["alpha"] * se_x[0], bool(sol.success)
    # (ax, ay, rot) and (ay, ax, rot + pi/2) are the same BRDF: report ax >= ay, as microfit.
    k = 0 if params["alpha_x"] >= params["alpha_y"] else 1
    alpha = max(params["alpha_x"], params["alpha_y"])
    return alpha, alpha * se_x[k], bool(sol.success)


def bench_scipy(model, wi, wo, y, truth, n):
    """A scipy loop over the first ``n`` tables (one pass: no compile, nothing to warm)."""
    from benchmarks.numpy_model import LogResidualProblem, NumpyBRDF

    brdf = NumpyBRDF(model.ndf, anisotropic=model.anisotropic, diffuse=model.diffuse)
    t0, c0 = time.perf_counter(), time.process_time()
    est, se, ok = np.zeros(n), np.zeros(n), np.zeros(n, bool)
    with np.errstate(invalid="ignore", divide="ignore"):  # LM's trial steps may leave [0, 1]
        for i in range(n):
            # The same log loss and floor as microfit (1e-6 of each channel's largest value).
            problem = LogResidualProblem(brdf, wi[i], wo[i], y[i])
            est[i], se[i], ok[i] = _scipy_fit(problem, y.shape[2], model.anisotropic)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    key = _alpha_key(model)
    return _row("scipy loop (lm, exact J)", {key: est}, {key: se}, ok, float("nan"), truth,
                model, n, wall, wall, cpu)


def _capture(folder, size):
    from data_synth.capture import write_capture

    return write_capture(Path(folder) / f"cap{size}", size, seed=0, force=True)


def _fit_maps_cmd(manifest, out, *extra):
    return [sys.executable, "-m", "microfit.cli", "fit-maps", str(manifest), "--out-dir",
            str(out), "-q", *extra]


def bench_memory(sizes, folder):
    """Peak RSS (MiB) of one fit-maps process per capture size."""
    rows = []
    for size in sizes:
        manifest = _capture(folder, size)
        probe = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True); "
                 "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, "-c", probe,
                              *_fit_maps_cmd(manifest, Path(folder) / f"maps{size}")],
                             capture_output=True, text=True, check=True)
        wall = time.perf_counter() - t0
        rss = int(res.stdout.split()[-1]) / 1024
        capture_mb = size * size * 32 * 3 * 4 / 2**20
        rows.append(dict(size=size, rss_mib=rss, capture_mib=capture_mb, wall_s=wall))
        print(rows[-1], flush=True)
    return rows


def bench_kill(size, folder):
    """SIGKILL a fit-maps run a third of the way, resume it, compare with an uninterrupted one."""
    manifest = _capture(folder, size)
    whole, killed = Path(folder) / "whole", Path(folder) / "killed"
    t0 = time.perf_counter()
    subprocess.run(_fit_maps_cmd(manifest, whole), check=True)
    wall = time.perf_counter() - t0
    proc = subprocess.Popen(_fit_maps_cmd(manifest, killed))
    n_tiles = -(-size // max(1, 8192 // size))
    ckpt = killed / ".fit-maps"
    while proc.poll() is None and len(list(ckpt.glob("tile_*.npz"))) < n_tiles // 3:
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    before = len(list(ckpt.glob("tile_*.npz")))
    complete_before = (killed / "maps.json").exists()
    subprocess.run(_fit_maps_cmd(manifest, killed), check=True)
    doc = json.loads((killed / "maps.json").read_text())
    same = all((whole / f).read_bytes() == (killed / f).read_bytes()
               for f in (e["file"] for e in doc["files"].values()))
    row = dict(size=size, tiles=n_tiles, tiles_before_kill=before,
               maps_json_after_kill=complete_before,
               refitted_texels=doc["timing"]["fitted_texels_this_run"], identical=same,
               uninterrupted_wall_s=wall)
    print(row, flush=True)
    return row


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--texels", type=int, default=4096)
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--batch-tables", type=int, default=1000,
                   help="tables given to fit_batch (0: skip it; at most --texels)")
    p.add_argument("--scipy-tables", type=int, default=256,
                   help="tables fitted by the scipy loop (0: skip it; at most --texels)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--models", default="iso,aniso")
    p.add_argument("--out", default=None, help="write a markdown table here")
    p.add_argument("--memory", default=None, metavar="SIZES",
                   help="comma-separated capture sizes: peak RSS of fit-maps per size")
    p.add_argument("--kill", type=int, default=None, metavar="SIZE",
                   help="kill -9 a fit-maps run of a SIZE x SIZE capture and resume it")
    args = p.parse_args(argv)
    if args.memory or args.kill:
        with tempfile.TemporaryDirectory() as folder:
            if args.memory:
                rows = bench_memory([int(x) for x in args.memory.split(",")], folder)
                print("| capture | images | capture in float32 MiB | peak RSS MiB | wall s |")
                print("|---|---|---|---|---|")
                for r in rows:
                    print(f"| {r['size']} x {r['size']} | 32 | {r['capture_mib']:.0f} | "
                          f"{r['rss_mib']:.0f} | {r['wall_s']:.1f} |")
            if args.kill:
                bench_kill(args.kill, folder)
        return
    rows = []
    load_before = os.getloadavg()[0]
    COMMON["n"] = min(args.scipy_tables or args.batch_tables or args.texels, args.texels)
    for kind in args.models.split(","):
        model = microfit.Model(anisotropic=(kind == "aniso"))
        wi, wo, y, truth = make_tables(model, args.texels, args.samples)
        for dtype in ("float64", "float32"):
            rows.append(dict(model=kind, **bench_maps(model, dtype, wi, wo, y, truth,
                                                      args.repeat, args.steps)))
            print(rows[-1], flush=True)
        n_batch = min(args.batch_tables, args.texels)
        if n_batch:
            for engine, dtype in (("general", "float64"), ("auto", "float64"),
                                  ("auto", "float32")):
                rows.append(dict(model=kind, **bench_fit_batch(model, wi, wo, y, truth,
                                                               n_batch, args.repeat,
                                                               engine=engine, dtype=dtype)))
                print(rows[-1], flush=True)
        n_scipy = min(args.scipy_tables, args.texels)
        if n_scipy:
            rows.append(dict(model=kind, **bench_scipy(model, wi, wo, y, truth, n_scipy)))
            print(rows[-1], flush=True)
    head = ("| model | engine | tables | first call s | warm s | fits/s | CPU us/fit | "
            f"median rel alpha err | same, first {COMMON['n']} tables | converged | "
            "identifiable | alpha abs(z) < 2 |")
    lines = [head, "|" + "---|" * 12]
    for r in rows:
        lines.append(f"| {r['model']} | {r['engine']} | {r['n']} | {r['first_s']:.2f} | "
                     f"{r['wall_s']:.3f} | {r['fits_s']:,.0f} | {r['cpu_us']:.1f} | "
                     f"{r['err']:.2e} | {r['err_common']:.2e} | {r['converged']:.3f} | "
                     f"{r['identifiable']:.3f} | {r['z2']:.3f} |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        from microfit.io.atomic import atomic_write

        meta = (f"`python -m benchmarks.bench_maps --texels {args.texels} --samples "
                f"{args.samples} --batch-tables {args.batch_tables} --scipy-tables "
                f"{args.scipy_tables} --repeat {args.repeat}` "
                f"on {platform.machine()} ({jax.devices()[0].platform}, "
                f"{jax.local_device_count()} device(s)), jax {jax.__version__}. "
                f"Load average (1 min) {load_before:.1f} at the start, "
                f"{os.getloadavg()[0]:.1f} at the end: compare rows of one run only.\n\n")
        # The throughput section only: the file's later sections (## ...: memory, kill -9)
        # are kept as they are.
        out = Path(args.out)
        rest = ""
        if out.exists():
            old = out.read_text()
            rest = old[old.index("\n## "):] if "\n## " in old else ""
        atomic_write(out, "# microfit.maps throughput\n\n" + meta + text + "\n" + rest,
                     force=True)


if __name__ == "__main__":
    main()
