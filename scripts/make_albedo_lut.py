"""Compute the directional-albedo table shipped as ``microfit/data/albedo_lut.npz``.

``E(mu, alpha)`` (``F = 1``, height-correlated Smith masking) for GGX and Beckmann on a grid
uniform in ``s = sqrt(mu)`` and in ``r = sqrt(alpha)``, both over ``[0, 1]``, by the
deterministic quadrature of :func:`microfit.energy.albedo_quadrature` (an ``n x n``
Gauss-Legendre rule over the visible-normal warp of the unit square), and
``E_avg(alpha) = 2 integral E mu dmu`` of the interpolated table
(:func:`microfit.energy.average_albedo`). No random numbers: the same command reproduces the
same table (to the last bits of float64 on the same platform).

With ``--check`` it also states the accuracy of every cell, and stores it in the file:

* ``err_quad_<ndf>`` (at the nodes): ``|E_n - E_ref|``, the table against the same quadrature
  with ``--check-order`` points per axis (16 times as many points at the defaults);
* ``err_interp_<ndf>`` (at the centre of each cell): the Catmull-Rom interpolant of the table
  against the quadrature at the centre;
* ``E_avg_direct_<ndf>``: ``E_avg`` by a 32-point Gauss rule in ``mu`` over the quadrature
  itself, to compare with the consistent ``E_avg`` of the interpolant.

Usage (from the repository root; on the 2-core development machine, shared with other jobs,
the table took 100 s and ``--check`` another 30 min, most of it the Beckmann reference)::

    python scripts/make_albedo_lut.py --check --force
    python scripts/make_albedo_lut.py --exr albedo_lut.exr   # also export to OpenEXR
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from microfit import energy  # noqa: E402
from microfit.io.atomic import atomic_output  # noqa: E402

NDFS = ("ggx", "beckmann")
DEFAULT_OUTPUT = Path(__file__).resolve().parents[1] / "microfit" / "data" / energy.LUT_FILE


def interpolate_centres(table):
    """Catmull-Rom interpolant of ``table`` (on a uniform (r, s) grid) at the cell centres."""
    n_r, n_s = table.shape
    lut_like = energy.pad_linear(energy.pad_linear(table, 0), 1)
    t_r = np.arange(n_r - 1) + 0.5
    t_s = np.arange(n_s - 1) + 0.5
    w_r = energy.catmull_rom_weights(np.full(n_r - 1, 0.5), xp=np)
    w_s = energy.catmull_rom_weights(np.full(n_s - 1, 0.5), xp=np)
    i_r = np.floor(t_r).astype(int)
    i_s = np.floor(t_s).astype(int)
    out = np.zeros((n_r - 1, n_s - 1))
    for a in range(4):
        for b in range(4):
            out += np.outer(w_r[:, a], w_s[:, b]) * lut_like[np.ix_(i_r + a, i_s + b)]
    return out


def direct_average(r, ndf, order, n_mu=32):
    """``E_avg`` by Gauss-Legendre in ``mu`` applied to the quadrature itself."""
    x, w = np.polynomial.legendre.leggauss(n_mu)
    mu = 0.5 * (x + 1.0)
    table = energy.albedo_table(mu, r, ndf=ndf, n=order)
    return table @ (w * mu)  # 2 * sum(w/2 * E * mu)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n-mu", type=int, default=32, help="nodes in sqrt(mu) (default 32)")
    parser.add_argument("--n-r", type=int, default=32, help="nodes in r = sqrt(alpha) (default 32)")
    parser.add_argument("--order", type=int, default=256, help="Gauss points per axis (256)")
    parser.add_argument("--check", action="store_true", help="state the per-cell accuracy")
    parser.add_argument("--check-order", type=int, default=1024, help="reference order (1024)")
    parser.add_argument("-o", "--output", type=Path, default=DEFAULT_OUTPUT)
    parser.add_argument("--exr", type=Path, help="also export the table to this OpenEXR file")
    parser.add_argument("--force", action="store_true", help="overwrite existing outputs")
    args = parser.parse_args(argv)

    for path in (args.output, args.exr):
        if path is not None and path.exists() and not args.force:
            parser.error(f"{path} exists; pass --force to overwrite it")

    s = np.linspace(0.0, 1.0, args.n_mu)
    mu = s * s
    r = np.linspace(0.0, 1.0, args.n_r)
    arrays = {"mu": mu, "s": s, "r": r, "ndfs": np.array(NDFS)}
    meta = {
        "axes": "E_<ndf>[j, i] = E(mu = s[i]^2, alpha = r[j]^2); s, r uniform on [0, 1]",
        "quantity": "directional albedo of the single-scattering specular BRDF, F = 1",
        "masking": "height-correlated Smith (Heitz 2014, eq. 99)",
        "quadrature": (
            f"{args.order} x {args.order} Gauss-Legendre over the visible-normal warp of "
            "[0,1]^2 (GGX: Heitz 2018; Beckmann: Heitz & d'Eon 2014); mu clamped to 1e-6; "
            "r = 0 set to E = 1 (mirror)"
        ),
        "E_avg": "2 * integral E mu dmu of the Catmull-Rom interpolant in (s, r), exact",
        "interpolation": "separable Catmull-Rom in (s = sqrt(mu), r = sqrt(alpha))",
        "script": "scripts/make_albedo_lut.py",
        "order": args.order,
    }
    summary = []
    for ndf in NDFS:
        start = time.perf_counter()
        table = energy.albedo_table(mu, r, ndf=ndf, n=args.order)
        arrays[f"E_{ndf}"] = table
        arrays[f"E_avg_{ndf}"] = energy.average_albedo(table)
        print(f"{ndf}: table in {time.perf_counter() - start:.1f} s", flush=True)
        if args.check:
            start = time.perf_counter()
            ref = energy.albedo_table(mu, r, ndf=ndf, n=args.check_order)
            err_quad = np.abs(table - ref)
            s_c, r_c = 0.5 * (s[1:] + s[:-1]), 0.5 * (r[1:] + r[:-1])
            centre = energy.albedo_table(s_c * s_c, r_c, ndf=ndf, n=args.order)
            err_interp = np.abs(interpolate_centres(table) - centre)
            avg_direct = direct_average(r, ndf, args.order)
            arrays[f"err_quad_{ndf}"] = err_quad
            arrays[f"err_interp_{ndf}"] = err_interp
            arrays[f"E_avg_direct_{ndf}"] = avg_direct
            meta["check_order"] = args.check_order
            mu_c = (s_c * s_c)[None, :]
            alpha_c = (r_c * r_c)[:, None]
            regions = {
                "all cells": np.ones_like(err_interp, dtype=bool),
                "mu >= 0.01": np.broadcast_to(mu_c >= 0.01, err_interp.shape),
                "mu >= 0.1, alpha >= 0.05": (mu_c >= 0.1) & (alpha_c >= 0.05),
            }
            summary.append(f"{ndf}: max quadrature error at the nodes {err_quad.max():.2e}")
            for name, sel in regions.items():
                summary.append(f"{ndf}: max interpolation error ({name}) {err_interp[sel].max():.2e}")
            summary.append(
                f"{ndf}: max |E_avg(interpolant) - E_avg(direct)| "
                f"{np.abs(arrays[f'E_avg_{ndf}'] - avg_direct).max():.2e}"
            )
            print(f"{ndf}: check in {time.perf_counter() - start:.1f} s", flush=True)
    arrays.update({f"meta_{key}": np.array(value) for key, value in meta.items()})

    args.output.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(args.output, "wb", force=True) as f:  # the shipped table is rebuilt
        np.savez_compressed(f, **arrays)
    print(f"wrote {args.output}")
    for line in summary:
        print(line)
    if args.exr is not None:
        from microfit.io import exr

        exr.export_lut(args.exr, energy.read_lut(args.output), force=args.force)
        print(f"wrote {args.exr}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
