"""Do the entry points agree? 256 isotropic GGX tables of 64 rows, one shared geometry.

Alpha log-uniform in [0.05, 0.6], F0 uniform in [0.1, 0.9], 5 % log-normal noise (issue 22's
case). Fitted by ``fit_texels`` (float64), ``fit_batch(engine="texels")``,
``fit_batch(engine="general")`` (the reference) and, with ``--single N``, ``microfit.fit`` on
the first ``N`` tables. Reported per entry point: the fraction converged, the largest
``|alpha - alpha_ref| / se_ref`` and the largest relative stderr difference to the reference
over the tables both converged.

Usage::

    python benchmarks/bench_engines.py [--tables 256] [--single 16]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

import microfit
from microfit.frames import uniform_hemisphere


def make_tables(n=256, rows=64, seed=22, noise=0.05, model=microfit.Model()):
    """``n`` tables of ``rows`` rows sharing one random geometry; returns (tables, y, wi, wo)."""
    rng = np.random.default_rng(seed)
    wi = uniform_hemisphere(rows, rng, min_elevation_deg=5.0)
    wo = uniform_hemisphere(rows, rng, min_elevation_deg=5.0)
    truth = {"alpha": np.exp(rng.uniform(np.log(0.05), np.log(0.6), n)),
             "f0": rng.uniform(0.1, 0.9, (n, 3))}
    with jax.enable_x64(True):
        f = np.asarray(jax.vmap(model.eval, in_axes=(0, None, None))(truth, wi, wo))
    y = f * np.exp(noise * rng.standard_normal(f.shape))
    tables = [microfit.MeasurementTable.from_arrays(wi, wo, y[i]) for i in range(n)]
    return tables, y, wi, wo


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tables", type=int, default=256)
    p.add_argument("--single", type=int, default=0)
    a = p.parse_args(argv)
    tables, y, wi, wo = make_tables(a.tables)
    from microfit.maps import SolverConfig, fit_texels

    t0 = time.process_time()
    ref = microfit.fit_batch(tables, microfit.Model(), engine="general")
    rows = {}
    tx = jax.device_get(fit_texels(y, wi, wo, config=SolverConfig(dtype="float64")))
    rows["fit_texels"] = (np.asarray(tx.converged), np.asarray(tx.params["alpha"]),
                          np.asarray(tx.stderr["alpha"]))
    bt = microfit.fit_batch(tables, microfit.Model(), engine="texels")
    rows["fit_batch texels"] = (bt.converged, bt.params["alpha"], bt.stderr["alpha"])
    rows["fit_batch general"] = (ref.converged, ref.params["alpha"], ref.stderr["alpha"])
    if a.single:
        fs = [microfit.fit(t, microfit.Model()) for t in tables[: a.single]]
        rows["fit"] = (np.array([f.converged for f in fs]),
                       np.array([f.params["alpha"] for f in fs]),
                       np.array([f.stderr["alpha"] for f in fs]))
    print(f"{a.tables} tables x {y.shape[1]} rows; CPU {time.process_time() - t0:.1f} s")
    print("| entry point | converged | max |d alpha| / se | max stderr rel. diff |")
    print("|---|---|---|---|")
    for name, (conv, alpha, se) in rows.items():
        k = len(conv)
        both = conv & ref.converged[:k]
        da = np.abs(alpha - ref.params["alpha"][:k]) / ref.stderr["alpha"][:k]
        ds = np.abs(se / ref.stderr["alpha"][:k] - 1)
        print(f"| {name} | {conv.mean():.2%} ({(~conv).sum()} not) | "
              f"{np.max(np.where(both, da, 0)):.3g} (all: {np.max(da):.3g}) | "
              f"{np.max(np.where(both, ds, 0)):.3g} (all: {np.max(ds):.3g}) |")


if __name__ == "__main__":
    main()
