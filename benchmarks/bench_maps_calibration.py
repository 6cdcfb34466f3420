"""Calibration of microfit.maps' stderr maps: z-score coverage per map, per model, per region.

For each model (GGX / Beckmann, isotropic / anisotropic, with diffuse) a synthetic capture
of ``--size`` x ``--size`` texels is rendered with that model (``data_synth.capture``: four
regions, F0 gradients, 32 light/view pairs, 2 % log-normal noise; the isotropic captures
have no brushed region) and fitted in one batch by :func:`microfit.maps.fit_texels`. For
every map and channel it prints the z-scores ``(fit - truth) / stderr`` over texels: the
fraction within 2 (the issue's target: >= 0.9; a Gaussian gives 0.954), their standard
deviation (1 when calibrated), the fraction within 2 per region, and the converged /
identifiable fractions. ``--truth random`` draws every texel's parameters instead (alpha
log-uniform in [0.02, 0.5]; anisotropic: ratio up to 4, any rotation; F0 and diffuse
uniform), with the same light/view pairs. ``--truth tables`` fits ``bench_maps.py``'s tables
instead (64 random light/view pairs per texel, 5 % noise, no diffuse lobe: where Beckmann's
tail puts most samples under the log floor).

Run: ``python -m benchmarks.bench_maps_calibration --size 48`` (2,304 texels per model).
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

MODELS = {"ggx-iso": ("ggx", False), "ggx-aniso": ("ggx", True),
          "beckmann-iso": ("beckmann", False), "beckmann-aniso": ("beckmann", True)}
REGIONS = ("rough", "smooth", "brushed", "medium")


def capture_data(size, ndf, anisotropic, diffuse, seed, truth_kind):
    """``(y (T, M, C), weight, wi, wo, truth dict of (T[, C]) arrays, region (T,))``."""
    import jax

    import microfit
    from data_synth.capture import render_capture
    from data_synth.noise import apply_noise, parse_noise
    from microfit.maps import Capture

    n = size * size
    if truth_kind == "tables":
        from benchmarks.bench_maps import make_tables

        model = microfit.Model(ndf=ndf, anisotropic=anisotropic)
        wi, wo, y, truth = make_tables(model, n, 64, seed)
        key = "alpha_x" if anisotropic else "alpha"  # alpha_x >= alpha_y there already
        region = np.digitize(np.log(truth[key]), np.log([0.05, 0.1, 0.2]))
        return y, np.ones_like(y), wi, wo, truth, region
    cap = render_capture(size, ndf=ndf, anisotropic=anisotropic, diffuse=diffuse, seed=seed)
    truth = {k: v.reshape(n, *v.shape[2:]) for k, v in cap.truth.items()}
    u = np.broadcast_to(np.linspace(0, 1, size)[None, :], (size, size))
    v = np.broadcast_to(np.linspace(0, 1, size)[:, None], (size, size))
    region = np.where(v < 0.5, np.where(u < 0.5, 0, 1), np.where(u < 0.5, 2, 3)).reshape(n)
    band = Capture.from_arrays(cap.pixels, cap.lights, cap.views).read_rows(0, size - 1)
    if truth_kind == "capture":
        return band.y, band.weight, band.wi, band.wo, truth, region
    rng = np.random.default_rng(seed)
    alpha = np.exp(rng.uniform(math.log(0.02), math.log(0.5), n))
    ratio = np.exp(rng.uniform(0.0, math.log(4.0), n)) if anisotropic else np.ones(n)
    truth = {"alpha_x": alpha * np.sqrt(ratio), "alpha_y": alpha / np.sqrt(ratio),
             "rotation": rng.uniform(-math.pi / 2, math.pi / 2, n) if anisotropic
             else np.zeros(n),
             "f0": rng.uniform(0.05, 0.95, (n, 3))}
    if diffuse:
        truth["diffuse_albedo"] = rng.uniform(0.02, 0.5, (n, 3))
    truth["alpha_x"] = np.minimum(truth["alpha_x"], 0.95)
    if not anisotropic:
        truth["alpha"] = truth["alpha_x"]
    region = np.digitize(np.log(alpha), np.log([0.05, 0.1, 0.2]))  # 4 alpha bins
    model = microfit.Model(ndf=ndf, anisotropic=True, diffuse=diffuse)
    keys = model.param_names
    with jax.enable_x64(True):
        f = np.asarray(jax.vmap(lambda p: jax.vmap(lambda a, b: model.eval(p, a, b))(
            band.wi, band.wo))({k: truth[k] for k in keys}))  # (T, M, C)
    stages = parse_noise("lognormal:sigma=0.02")
    y = apply_noise(stages, f.reshape(-1, 3), np.repeat(band.wi, n, 0),
                    np.repeat(band.wo, n, 0), np.random.SeedSequence(seed + 1)).values
    return y.reshape(f.shape), np.ones_like(f), band.wi, band.wo, truth, region


def z_scores(fit, truth, name):
    """``(z (T, C), fit minus truth)`` of one map (rotation: difference modulo pi)."""
    got = np.asarray(fit.params[name], float)
    err = np.asarray(fit.stderr[name], float)
    diff = got - truth[name]
    if name == "rotation":
        diff = np.mod(diff + np.pi / 2, np.pi) - np.pi / 2
    z = diff / err
    return (z if z.ndim == 2 else z[:, None]), diff


def report(label, fit, truth, region, model, region_names):
    conv = np.asarray(fit.converged)
    ident = np.asarray(fit.identifiable)
    print(f"\n## {label}: {len(conv)} texels, converged {conv.mean():.3f}, identifiable "
          f"{ident.mean():.3f}, median rss/dof {np.median(fit.objective / fit.dof):.2e}")
    names = model.param_names
    head = " | ".join(f"{r} |z|<2" for r in region_names)
    print(f"| map | ch | |z|<2 all | |z|<2 identifiable | std z | {head} |")
    print("|---|---|---|---|---|" + "---|" * len(region_names))
    rows = {}
    for name in names:
        z, _ = z_scores(fit, truth, name)
        sel = np.ones(len(conv), bool)
        if name == "rotation":  # defined where the texel is anisotropic
            sel = np.abs(truth["alpha_x"] / truth["alpha_y"] - 1) > 0.2
        for c in range(z.shape[1]):
            zc = z[:, c]
            ok = np.abs(zc) < 2
            within = ok[sel].mean()
            within_id = ok[sel & ident].mean() if (sel & ident).any() else float("nan")
            per = [ok[sel & (region == r)].mean() if (sel & (region == r)).any()
                   else float("nan") for r in range(len(region_names))]
            finite = np.isfinite(zc) & sel
            std = np.std(np.clip(zc[finite], -10, 10))
            ch = "RGB"[c] if z.shape[1] == 3 else "-"
            print(f"| {name} | {ch} | {within:.3f} | {within_id:.3f} | {std:.2f} | "
                  + " | ".join(f"{p:.3f}" for p in per) + " |")
            rows[(name, ch)] = within
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", type=int, default=48)
    p.add_argument("--models", default=",".join(MODELS))
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--truth", default="capture", choices=("capture", "random", "tables"))
    p.add_argument("--no-diffuse", action="store_true", help="bare metals (no diffuse lobe)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    import jax

    import microfit
    from microfit.maps import SolverConfig, fit_texels

    print(f"# bench_maps_calibration --size {args.size} --dtype {args.dtype} --truth "
          f"{args.truth} (steps {args.steps or 'default'}), jax {jax.__version__}")
    region_names = REGIONS if args.truth == "capture" else ("a<0.05", "a<0.1", "a<0.2",
                                                            "a>=0.2")
    if args.truth == "tables":
        args.no_diffuse = True
    for key in args.models.split(","):
        ndf, aniso = MODELS[key]
        diffuse = not args.no_diffuse
        y, w, wi, wo, truth, region = capture_data(args.size, ndf, aniso, diffuse, args.seed,
                                                   args.truth)
        model = microfit.Model(ndf=ndf, anisotropic=aniso, diffuse=diffuse)
        config = SolverConfig(model, dtype=args.dtype, steps=args.steps)
        t0 = time.perf_counter()
        fit = jax.device_get(fit_texels(y, wi, wo, w, config=config))
        wall = time.perf_counter() - t0
        report(f"{key}{'' if diffuse else ' no diffuse'} ({args.dtype}, {wall:.1f} s with "
               "compile)", fit, truth, region, model, region_names)
    return 0


if __name__ == "__main__":
    sys.exit(main())
