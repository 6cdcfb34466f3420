"""Robust-loss recovery: gold with gross outliers, the truth's distance in standard errors.

For each outlier pattern and fraction (0-5 %), the data-synth gold goniometer table (2,000
samples, log-normal noise 3 %) is fitted with the log and the robust loss; the table reports
``(alpha - 0.09) / stderr(alpha)`` and whether every F0 channel is within 3 SE too. Patterns:

* ``synth``: data-synth's ``outliers`` noise model (factors 3-30 either way, all channels of a
  row alike), the table with its sigma columns, as data-synth writes it;
* ``synth, no sigma``: the same rows without the sigma columns;
* ``glints``: one-sided bright outliers (x 3-30) on the rows nearest the specular peak's
  shoulder (half-vector angle 10-30 degrees), per channel independently, no sigma columns;
* ``dark``: one-sided dropouts (x 0.02-0.3) at random rows, no sigma columns.

Usage: ``python benchmarks/bench_robust.py [--seeds N] [--out benchmarks/results/robust.md]``
"""

import argparse
import sys
import tempfile
import time
import warnings
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import microfit  # noqa: E402
from data_synth import generate  # noqa: E402

ALPHA, F0 = 0.09, np.array([1.0, 0.782478510371, 0.343417190692])
FRACTIONS = (0.0, 0.01, 0.02, 0.03, 0.05)
PATTERNS = ("synth", "synth, no sigma", "glints", "dark")
LOSSES = ("log", "robust")


def table_for(pattern, fraction, seed, folder):
    noise = "lognormal:sigma=0.03"
    if pattern.startswith("synth") and fraction:
        noise += f"+outliers:fraction={fraction}"
    path = Path(folder) / f"gold_{seed}_{fraction}_{pattern[:5]}.csv"
    generate(material="gold", geometry="goniometer", samples=2000, noise=noise, seed=seed,
             output=path, force=True)
    t = microfit.MeasurementTable.read_csv(path)
    if pattern == "synth":
        return t
    values = np.array(t.values)
    rng = np.random.default_rng(1000 + seed)
    n = len(values)
    if pattern == "glints" and fraction:
        h = t.wi + t.wo
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        theta_h = np.degrees(np.arccos(np.clip(h[:, 2], -1, 1)))
        pool = np.flatnonzero((theta_h > 10) & (theta_h < 30))
        hit = rng.choice(pool, size=min(len(pool), round(fraction * n)), replace=False)
        values[hit] *= np.exp(rng.uniform(np.log(3), np.log(30), (len(hit), 3)))
    elif pattern == "dark" and fraction:
        hit = rng.choice(n, size=round(fraction * n), replace=False)
        values[hit] *= np.exp(rng.uniform(np.log(0.02), np.log(0.3), (len(hit), 1)))
    return microfit.MeasurementTable.from_arrays(t.wi, t.wo, values)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "robust.md")
    args = p.parse_args(argv)
    rows, worst = [], {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as folder, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for pattern in PATTERNS:
            for loss in LOSSES:
                cells = []
                for fraction in FRACTIONS:
                    zs, f0_ok, down = [], True, []
                    for seed in range(1, args.seeds + 1):
                        table = table_for(pattern, fraction, seed, folder)
                        r = microfit.fit(table, microfit.Model(), loss=loss)
                        zs.append((float(r.params["alpha"]) - ALPHA) / float(r.stderr["alpha"]))
                        f0 = np.asarray(r.params["f0"])
                        se = np.nan_to_num(np.asarray(r.stderr["f0"]), nan=0.0)  # at bound
                        f0_ok &= bool(np.all(np.abs(f0 - F0) <= 3 * se + 1e-3 * (F0 == 1.0)))
                        down.append(r.diagnostics.get("robust_downweighted"))
                    z = max(zs, key=abs)
                    worst[(pattern, loss, fraction)] = abs(z)
                    mark = "" if f0_ok else " (F0 off)"
                    d = f", {max(down)} down-weighted" if loss == "robust" else ""
                    cells.append(f"{z:+.1f}{mark}{d}")
                    print(pattern, loss, fraction, cells[-1], flush=True)
                rows.append(f"| {pattern} | {loss} | " + " | ".join(cells) + " |")
    elapsed = time.perf_counter() - t0
    head = " | ".join(f"{f:.0%}" for f in FRACTIONS)
    robust_max = max(v for (pt, loss, f), v in worst.items() if loss == "robust")
    text = f"""# Robust loss: gold with gross outliers, alpha error in standard errors

Command: `python benchmarks/bench_robust.py --seeds {args.seeds}` (loaded shared 2-core machine;
{elapsed:.0f} s). Table: data-synth gold, goniometer, 2,000 samples (1,950 rows), log-normal
noise 3 %; truth alpha = 0.09, F0 = (1.000, 0.782, 0.343). Cell: `(alpha - 0.09) / stderr(alpha)`
(the worst of {args.seeds} seed(s)); "(F0 off)" where some F0 channel is more than 3 SE from the
truth (F0 R = 1 is on its bound, where it has no standard error: allowed 0.001); for the robust
loss, the samples it treats as outliers (weight < 1/5, `fit.robust_downweighted`; the table has
1,950 rows, so 1 % is about 20). Patterns: `synth` is data-synth's `outliers` noise model (x 3-30
either way, a row's channels alike) with the sigma columns data-synth writes; `synth, no sigma`
the same rows without them; `glints` one-sided bright outliers (x 3-30, per channel) on the
specular shoulder (half-vector angle 10-30 deg); `dark` one-sided dropouts (x 0.02-0.3).
Python {sys.version.split()[0]}, jax {jax.__version__}.

| pattern | loss | {head} |
|---|---|{"---|" * len(FRACTIONS)}
""" + "\n".join(rows) + f"""

Worst robust cell: {robust_max:.1f} SE (the bar: within 3 SE at every fraction 0-5 %).
"""
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
