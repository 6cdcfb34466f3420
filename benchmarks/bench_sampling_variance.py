"""NDF versus visible-normal sampling: variance of the one-sample directional-albedo estimator.

For a white (F0 = 1) single-scattering GGX or Beckmann model and ``wo`` at grazing angles,
the estimator ``X = f(wi, wo) cos(theta_i) / pdf(wi)`` (0 for a sample below the horizon)
has mean ``E(mu_o)``; its variance decides how many samples a renderer needs. With visible
normals ``X = G2 / G1(wo)`` lies in ``[0, 1]``; with NDF sampling it carries
``(wo.m) / (cos(theta_o) cos(theta_m))``, unbounded at grazing angles.

The second table gives the directional albedo without compensation and the white furnace with
the Kulla-Conty compensation (``microfit.energy``). Results are printed as Markdown (they are
copied into ``benchmarks/results/energy.md``), not asserted: the tests assert.

Usage::

    python -m benchmarks.bench_sampling_variance            # ~1-2 min on 2 cores
    python -m benchmarks.bench_sampling_variance --n 200000 # quicker
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import microfit  # noqa: E402
from microfit import energy  # noqa: E402


def estimator_stats(model, params, mu_o, sampling, n, key):
    """Mean, variance and time per sample of the one-sample albedo estimator."""
    wo = jnp.asarray([np.sqrt(1.0 - mu_o * mu_o), 0.0, mu_o])
    wo_n = jnp.broadcast_to(wo, (n, 3))

    @jax.jit
    def run(key):
        wi, pdf = model.sample(params, wo_n, key, sampling=sampling)
        f = model.eval(params, wi, wo_n)[:, 0]
        ok = pdf > 0
        x = jnp.where(ok, f * wi[:, 2] / jnp.where(ok, pdf, 1.0), 0.0)
        return jnp.mean(x), jnp.var(x), jnp.max(x)

    jax.block_until_ready(run(key))  # compile
    start = time.perf_counter()
    mean, var, top = jax.block_until_ready(run(jax.random.fold_in(key, 1)))
    seconds = time.perf_counter() - start
    return float(mean), float(var), float(top), seconds / n


def variance_table(n, key):
    rows = [
        "| NDF | alpha | theta_o | E (quadrature) | sampling | mean +- 3 sigma | variance "
        "| max weight | Var(NDF) / Var(VNDF) | ns / sample |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for ndf in ("ggx", "beckmann"):
        model = microfit.Model(ndf=ndf)
        samplings = ("ndf", "vndf", "vndf-caps") if ndf == "ggx" else ("ndf", "vndf")
        for alpha in (0.5, 1.0):
            params = model.params(alpha=alpha, f0=1.0)
            for theta in (80.0, 85.0, 89.0):
                mu_o = float(np.cos(np.deg2rad(theta)))
                exact = float(energy.albedo_quadrature(mu_o, alpha, ndf=ndf, n=512))
                stats = {
                    s: estimator_stats(
                        model, params, mu_o, s, n, jax.random.fold_in(key, len(rows) * 8 + k)
                    )
                    for k, s in enumerate(samplings)
                }
                for s in samplings:
                    mean, var, top, sec = stats[s]
                    ratio = stats["ndf"][1] / var
                    rows.append(
                        f"| {ndf} | {alpha} | {theta:g} | {exact:.4f} | {s} "
                        f"| {mean:.4f} +- {3 * np.sqrt(var / n):.4f} | {var:.4g} | {top:.3g} "
                        f"| {ratio:.1f} | {sec * 1e9:.0f} |"
                    )
    return "\n".join(rows)


def furnace_table():
    rows = [
        "| NDF | alpha (r = sqrt(alpha)) | mu_o | E(mu_o) LUT | E(mu_o) quadrature | E_avg | "
        "furnace without compensation | furnace with compensation |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for ndf in ("ggx", "beckmann"):
        single = microfit.Model(ndf=ndf)
        multi = microfit.Model(ndf=ndf, multiscatter=True)
        for alpha, mu_o in [(1.0, 0.5), (1.0, 1.0), (0.25, 0.5), (0.25, 1.0), (0.05, 0.1),
                            (1.0, 0.1), (0.5, 0.3)]:
            params = {"alpha": jnp.asarray(alpha), "f0": jnp.ones(1)}
            e_lut = float(energy.albedo(mu_o, alpha, ndf=ndf))
            e_quad = float(energy.albedo_quadrature(mu_o, alpha, ndf=ndf, n=512))
            e_avg = float(energy.albedo_avg(alpha, ndf=ndf))
            f_single = float(energy.directional_reflectance(single, params, mu_o)[0])
            f_multi = float(energy.directional_reflectance(multi, params, mu_o)[0])
            rows.append(
                f"| {ndf} | {alpha:g} ({np.sqrt(alpha):.2f}) | {mu_o:g} | {e_lut:.4f} "
                f"| {e_quad:.4f} | {e_avg:.4f} | {f_single:.4f} | {f_multi:.4f} |"
            )
    return "\n".join(rows)


def furnace_extremes():
    """Worst furnace error with compensation over alpha in [0.05, 1], mu_o in [0.1, 1]."""
    lines = []
    alphas = np.geomspace(0.05, 1.0, 13)
    mus = np.linspace(0.1, 1.0, 10)
    aa, mm = np.meshgrid(alphas, mus, indexing="ij")
    for ndf in ("ggx", "beckmann"):
        multi = microfit.Model(ndf=ndf, multiscatter=True)

        def one(mu, alpha, multi=multi):
            return energy.directional_reflectance(multi, {"alpha": alpha, "f0": jnp.ones(1)}, mu)

        total = np.asarray(jax.vmap(one)(jnp.asarray(mm.ravel()), jnp.asarray(aa.ravel())))
        total = total[:, 0].reshape(aa.shape)
        k = np.unravel_index(np.argmax(np.abs(total - 1)), total.shape)
        lines.append(
            f"- {ndf}: max |furnace - 1| = {np.abs(total - 1).max():.2e} over a 13 x 10 grid "
            f"(at alpha = {aa[k]:.3f}, mu_o = {mm[k]:.2f}); min {total.min():.4f}, "
            f"max {total.max():.4f}"
        )
    # Anisotropic models: the isotropic table at sqrt(alpha_x alpha_y) (an approximation).
    model = microfit.Model(ndf="ggx", anisotropic=True, multiscatter=True)
    for ax, ay in [(0.5, 0.25), (1.0, 0.25), (0.2, 0.05)]:
        vals = []
        for mu_o in (0.2, 0.5, 1.0):
            for rotation in (0.0, np.pi / 2):
                p = model.params(alpha_x=ax, alpha_y=ay, rotation=rotation, f0=1.0)
                vals.append(float(energy.directional_reflectance(model, p, mu_o)[0]))
        lines.append(
            f"- ggx anisotropic alpha = ({ax}, {ay}): furnace with compensation in "
            f"[{min(vals):.4f}, {max(vals):.4f}] (mu_o in {{0.2, 0.5, 1}}, wo along and across "
            "the tangent)"
        )
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=1_000_000, help="samples per estimate")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    key = jax.random.key(args.seed)
    print(f"## One-sample albedo estimator, N = {args.n} samples per row\n")
    print(variance_table(args.n, key))
    print("\n## Directional albedo and white furnace (F0 = 1)\n")
    print(furnace_table())
    print()
    print(furnace_extremes())


if __name__ == "__main__":
    main()
