"""Model evaluations per second: microfit (JAX) against the plain-numpy BRDF, same run.

For isotropic and anisotropic GGX (height-correlated Smith, Schlick RGB F0), float32 and
float64, at N direction pairs (default 10^6), this times

- ``value``: the BRDF values, three ways on the JAX side: the public ``Model.eval`` on
  ``(N, 3)`` device arrays (returns ``(N, 3)``), the structure-of-arrays path
  (``Model.traced_eval_channels`` on component arrays, returning one 1-D array per channel; half
  vector and cosines included), and the fit's path, ``Model.traced_eval_geometry`` on the
  parameter-independent geometry (``microfit.model.geometry``) computed once beforehand;
  numpy: ``NumpyBRDF.eval`` (half vector and cosines included) and ``eval_channels`` on its
  geometry computed once.
- ``value + Jacobian``: with respect to every free parameter of the model (P = 4 isotropic:
  alpha and F0 RGB; P = 6 anisotropic: alpha_x, alpha_y, rotation and F0 RGB), via
  ``jax.jacfwd`` over the parameter vector, and via the fit's own structured Jacobian
  (``microfit.fitting.internals.residual`` + ``jacobian``: log residual and its Jacobian in the
  unconstrained variables, per channel) and its normal terms (``normal_terms``), both on the
  data of ``internals.prepare`` (geometry and data terms precomputed once, not timed); numpy:
  the hand-derived analytic Jacobian and the forward finite differences scipy would use
  (P + 1 evaluations), geometry included.

Every figure is the median over ``--repeats`` calls (compiled and warmed first); ratios are
against numpy's value evaluation in the same process. Results go to ``results/eval.md``
(an existing one is replaced only with ``--force``; ``--no-write`` prints only).

    python -m benchmarks.bench_eval --force            # full: N = 10^6, 7 repeats
    python -m benchmarks.bench_eval --quick --force    # N = 10^6, 3 repeats, fewer variants
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import microfit  # noqa: E402
from microfit.io.atomic import check_target  # noqa: E402
from microfit.fitting import internals  # noqa: E402
from microfit.model import geometry  # noqa: E402
from microfit.frames import uniform_hemisphere  # noqa: E402
from benchmarks.common import RESULTS, markdown_table, timed, write_result  # noqa: E402,F401
from benchmarks.numpy_model import NumpyBRDF  # noqa: E402

# ---------------------------------------------------------------------- the cases
CASES = {
    "iso GGX": (dict(ndf="ggx"), dict(alpha=0.12, f0=[0.95, 0.64, 0.54])),
    "aniso GGX": (dict(ndf="ggx", anisotropic=True),
                  dict(alpha_x=0.3, alpha_y=0.08, rotation=0.5, f0=[0.91, 0.92, 0.92])),
}


def _param_vector(model, params):
    names = list(model.param_names)
    vec = jnp.concatenate([jnp.atleast_1d(params[n]) for n in names])
    sizes = [jnp.atleast_1d(params[n]).size for n in names]

    def unvec(v):
        out, i = {}, 0
        for name, size in zip(names, sizes):
            out[name] = v[i : i + size] if name == "f0" else v[i]
            i += size
        return out

    return vec, unvec


def bench_case(label, dtype, n, repeats, quick, rng):
    kw_model, kw_params = CASES[label]
    model = microfit.Model(**kw_model)
    brdf = NumpyBRDF(kw_model["ndf"], kw_model.get("anisotropic", False))
    np_dtype = np.dtype(dtype)
    jdt = jnp.float32 if dtype == "float32" else jnp.float64
    params = model.params(**kw_params, dtype=jdt)
    np_params = {k: np.asarray(v, np.float64) for k, v in params.items()}
    wi64, wo64 = uniform_hemisphere(n, rng), uniform_hemisphere(n, rng)
    wi, wo = wi64.astype(np_dtype), wo64.astype(np_dtype)
    wi_d, wo_d = jax.device_put(jnp.asarray(wi)), jax.device_put(jnp.asarray(wo))
    comps_i = tuple(jnp.asarray(np.ascontiguousarray(wi[:, k])) for k in range(3))
    comps_o = tuple(jnp.asarray(np.ascontiguousarray(wo[:, k])) for k in range(3))
    rows = []

    def row(variant, impl, seconds, p=None):
        rows.append(dict(case=label, dtype=dtype, variant=variant, impl=impl, seconds=float(seconds),
                         cpu=seconds.cpu, p=p))

    # --- numpy
    t_np = timed(lambda: brdf.eval(np_params, wi, wo, dtype=np_dtype), repeats)
    row("value", "numpy", t_np)
    geom_pre = brdf.geometry(wi, wo, np_dtype)
    row("value", "numpy, geometry precomputed (as in the scipy fit baseline)",
        timed(lambda: brdf.eval_channels(np_params, geom_pre), repeats))
    check_np = brdf.eval(np_params, wi, wo, dtype=np_dtype)
    assert check_np.dtype == np_dtype

    # --- JAX value, public API (AoS in and out)
    ev = lambda: jax.block_until_ready(model.eval(params, wi_d, wo_d))  # noqa: E731
    out = ev()
    assert out.dtype == np_dtype, (out.dtype, dtype)
    tol = 1e-4 if dtype == "float32" else 1e-10
    ref = brdf.eval(np_params, wi64, wo64)
    np.testing.assert_allclose(np.asarray(out, np.float64), ref, rtol=tol, atol=1e-30)
    row("value", "microfit `Model.eval` ((N,3) in/out)", timed(ev, repeats))

    # --- JAX value, structure of arrays (geometry included)
    soa = jax.jit(lambda p, a, b: model.traced_eval_channels(p, a, b))
    row("value", "microfit SoA `traced_eval_channels`",
        timed(lambda: jax.block_until_ready(soa(params, comps_i, comps_o)), repeats))

    # --- JAX value, geometry precomputed once (the fit's and the posterior's path)
    geo = jax.block_until_ready(jax.jit(lambda a, b: geometry(a, b, jdt))(comps_i, comps_o))
    soa_geo = jax.jit(lambda p, g: model.traced_eval_geometry(p, g))
    got = soa_geo(params, geo)
    assert got[0].dtype == np_dtype, (got[0].dtype, dtype)
    np.testing.assert_allclose(np.stack([np.asarray(c, np.float64) for c in got], axis=-1),
                               ref, rtol=tol, atol=1e-30)
    row("value", "microfit `traced_eval_geometry`, geometry precomputed (as in the fit)",
        timed(lambda: jax.block_until_ready(soa_geo(params, geo)), repeats))

    # --- value + Jacobian
    vec, unvec = _param_vector(model, params)
    p_count = int(vec.size)
    def numpy_analytic():
        g = brdf.geometry(wi, wo, np_dtype)
        return brdf.jacobian_channels(np_params, g)

    row("value+J", "numpy analytic J", timed(numpy_analytic, repeats), p_count)

    if not quick:
        def numpy_fd():
            g = brdf.geometry(wi, wo, np_dtype)
            base = brdf.eval_channels(np_params, g)
            flat = np.concatenate([np.atleast_1d(np_params[k]) for k in model.param_names])
            for j in range(flat.size):
                q = flat.copy()
                q[j] += 1e-7
                pp, i = {}, 0
                for name in model.param_names:
                    size = np.atleast_1d(np_params[name]).size
                    pp[name] = q[i : i + size] if name == "f0" else q[i]
                    i += size
                brdf.eval_channels(pp, g)
            return base

        row("value+J", f"numpy forward differences ({p_count + 1} evals)",
            timed(numpy_fd, max(1, repeats // 2)), p_count)

    val_jac = jax.jit(lambda v, a, b: (model.traced_eval(unvec(v), a, b),
                                       jax.jacfwd(lambda u: model.traced_eval(unvec(u), a, b))(v)))
    row("value+J", "microfit `jax.jacfwd` (value + (N,C,P))",
        timed(lambda: jax.block_until_ready(val_jac(vec, wi_d, wo_d)), repeats), p_count)

    # The fit's structured Jacobian: log residual + per-channel (N, P) Jacobians, on the
    # fit's data (geometry and log data precomputed by `prepare`, outside the timing).
    layout = internals.Layout(tuple(model.param_names),
                        tuple(3 if n == "f0" else 1 for n in model.param_names))
    y = ref.astype(np_dtype) * np.exp(0.01 * rng.standard_normal(ref.shape)).astype(np_dtype)
    table = microfit.MeasurementTable.from_arrays(wi64, wo64, y.astype(np.float64))
    args = internals.prepare(table, "log", {}, None, None, jdt)
    z = layout.pack(params).astype(jdt)
    fit_jac = jax.jit(lambda z, args: (internals.residual(model, layout, "log", z, args),
                                       internals.jacobian(model, layout, "log", z, args)))
    r, js = fit_jac(z, args)
    assert js[0].dtype == np_dtype and js[0].shape == (n, p_count)
    row("value+J", "microfit fit `residual` + `jacobian` (log residual; geometry "
        "precomputed)",
        timed(lambda: jax.block_until_ready(fit_jac(z, args)), repeats), p_count)
    normal = jax.jit(lambda z, args: internals.normal_terms(model, layout, "log", z, args))
    row("value+J", "microfit fit `normal_terms` (J^T J, J^T r, r^T r; geometry "
        "precomputed)",
        timed(lambda: jax.block_until_ready(normal(z, args)), repeats), p_count)
    return rows, t_np


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="3 repeats, fewer variants")
    parser.add_argument("-n", type=int, default=10**6, help="direction pairs (default 10^6)")
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--no-write", action="store_true", help="print only")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing results/eval.md (refused otherwise)")
    args = parser.parse_args(argv)
    if not args.no_write:
        try:  # refuse before the work, not after it
            check_target(RESULTS / "eval.md", force=args.force)
        except OSError as exc:
            parser.exit(2, f"bench_eval: error: {exc}\n")
    repeats = args.repeats or (3 if args.quick else 7)
    rng = np.random.default_rng(0)
    all_rows = []
    t_start = time.perf_counter()
    for label in CASES:
        for dtype in ("float32", "float64"):
            rows, t_np = bench_case(label, dtype, args.n, repeats, args.quick, rng)
            for r in rows:
                r["ratio"] = t_np / r["seconds"]
                r["ratio_cpu"] = t_np.cpu / r["cpu"]
                rate = args.n / r["seconds"] / 1e6
                print(f"{label:10s} {dtype:8s} {r['variant']:8s} {r['impl']:60s} "
                      f"{r['seconds'] * 1e3:9.2f} ms {rate:9.1f} M/s  x{r['ratio']:.2f}"
                      f"  (CPU {r['cpu'] * 1e3:9.2f} ms, x{r['ratio_cpu']:.2f})",
                      flush=True)
            all_rows += rows
    elapsed = time.perf_counter() - t_start
    table = markdown_table(
        ["case", "dtype", "what", "implementation", "P", "median wall ms", "M evals/s (wall)",
         "vs numpy value (wall)", "median CPU ms", "M evals/s (CPU)", "vs numpy value (CPU)"],
        [(r["case"], r["dtype"], r["variant"], r["impl"], r["p"] or "",
          f"{r['seconds'] * 1e3:.1f}", f"{args.n / r['seconds'] / 1e6:.1f}",
          f"{r['ratio']:.2f}x", f"{r['cpu'] * 1e3:.1f}", f"{args.n / r['cpu'] / 1e6:.1f}",
          f"{r['ratio_cpu']:.2f}x") for r in all_rows],
    )
    command = "python -m benchmarks.bench_eval --force" + (" --quick" if args.quick else "") + (
        f" -n {args.n}" if args.n != 10**6 else "") + (
        f" --repeats {args.repeats}" if args.repeats else "")
    notes = [
        f"N = {args.n:,} direction pairs (uniform over the hemisphere above 2 degrees), "
        f"median of {repeats} calls after a warm-up call; compile time excluded. "
        "M evals/s = N / median time (for value+J: samples with their full Jacobian per "
        "second). 'vs numpy value' = numpy's value time / this time, same process. CPU = "
        "process CPU time (all threads; numpy uses one): on a shared, overloaded machine the "
        "wall time includes waiting for a core, the CPU time much less so. Where the JAX CPU "
        "time exceeds its wall time, XLA used more than one core.",
        "",
        "Inputs are device arrays already (no host transfer timed); float32 rows use float32 "
        "inputs (x64 stays enabled, so the dtype follows the inputs; each output's dtype is "
        "asserted). numpy is single-threaded; XLA:CPU may use several cores.",
        "",
        table,
        "",
        f"Total benchmark time {elapsed:.0f} s.",
    ]
    if not args.no_write:
        path = write_result("eval", "Model evaluation rate", command, notes, args.force)
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
