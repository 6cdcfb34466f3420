"""Every valid model configuration recovered, and the standard errors calibrated per problem.

Two measurements ([engine] issue 22), written to ``benchmarks/results/calibration.md`` and
``benchmarks/results/recovery_all.md``:

- **Recovery over every valid configuration**: NDF x masking x Fresnel x diffuse x
  anisotropy x multiscatter, 120 valid of 192 (multiscatter needs height-correlated Smith
  masking). Each is fitted by :func:`microfit.fit` to its noise-free table of
  ``tests/fitting/test_recovery.py`` (300 monochrome rows, that file's truths); every free
  parameter must be recovered to its ``REL_TOL`` (1e-5 relative, rotation absolute) and the
  fit must converge. The suite fits 4 rows of a pairwise covering array of them.
- **Calibration per problem of the engine matrix** (iso/aniso, GGX/Beckmann, diffuse,
  conductor, a fixed parameter, float32, near-mirror): ``M`` tables with Gaussian noise of a
  known sigma (given to the fit, so the covariance is absolute), each fitted by
  :func:`microfit.fit` with ``loss="sigma"`` (the maximum-likelihood loss of that noise; the
  default log loss weights the residuals by the noisy data and is biased by ~1.5 SE in F0
  at 5 % noise on these tables); per free entry the z-score ``(estimate - truth) / stderr``.
  The fraction with ``|z| < 1``, pooled over a problem's entries, must lie within 2
  binomial standard errors of 0.6827 (each entry's within 3.29), a band that fails both
  ways (error bars too small *and* too large).

Exit status 1 if a configuration misses its tolerance or a coverage leaves its band.

Run from the repository root (2 quiet cores: ~15 min for ``--recovery``, ~3 min for
``--calibration``)::

    PYTHONPATH=tests:tests/fitting python -m benchmarks.bench_configs [--recovery] [--calibration]
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import microfit  # noqa: E402
import test_recovery as tr  # noqa: E402
from fit_cases import fit_quiet, noise_free_table, recovery_errors  # noqa: E402
from microfit.frames import uniform_hemisphere  # noqa: E402
from microfit.params import parse_label  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"

#: The probability of ``|z| < 1`` for a standard normal z.
COVERAGE_1SD = math.erf(1 / math.sqrt(2))


def valid_configs():
    """Every valid combination of :data:`test_recovery.OPTIONS`, in a fixed order."""
    out = []
    for values in itertools.product(*tr.OPTIONS.values()):
        config = dict(zip(tr.OPTIONS, values))
        try:
            microfit.Model(**config)
        except ValueError:
            continue
        out.append(config)
    return out


def recovery():
    """The recovery table (markdown lines) and the number of failures."""
    lines = ["| configuration | converged | worst error | fit (s, compile included) |",
             "|---|---|---|---|"]
    failed = 0
    for config in valid_configs():
        model, truth = tr.truth_of(config)
        table = noise_free_table(model, truth)
        t0 = time.perf_counter()
        result, _ = fit_quiet(table, model, starts=1, coarse=None)
        seconds = time.perf_counter() - t0
        worst = max(recovery_errors(result, truth).values())
        ok = bool(result.converged) and worst < tr.REL_TOL
        failed += not ok
        lines.append(f"| {tr.config_id(config)} | {result.converged} | {worst:.1e}"
                     f"{'' if ok else ' **FAIL**'} | {seconds:.1f} |")
        print(lines[-1], flush=True)
    lines.append(f"\n{len(valid_configs())} configurations, {failed} failure(s) "
                 f"(tolerance {tr.REL_TOL:g}, every free parameter)")
    return lines, failed


#: Calibration problems: name -> (model, truth, fixed, dtype). Truths away from every bound.
PROBLEMS = {
    "iso ggx": (microfit.Model(), dict(alpha=0.15, f0=[0.8, 0.5, 0.3]), None, "float64"),
    "aniso ggx": (microfit.Model(anisotropic=True),
                  dict(alpha_x=0.25, alpha_y=0.1, rotation=0.4, f0=[0.8, 0.5, 0.3]), None,
                  "float64"),
    "iso beckmann": (microfit.Model(ndf="beckmann"), dict(alpha=0.2, f0=[0.6, 0.6, 0.6]), None,
                     "float64"),
    "diffuse": (microfit.Model(diffuse=True),
                dict(alpha=0.2, f0=[0.05, 0.05, 0.05], diffuse_albedo=[0.5, 0.3, 0.2]), None,
                "float64"),
    "conductor": (microfit.Model(fresnel="conductor"),
                  dict(alpha=0.15, eta=[0.3, 0.6, 1.2], k=[3.0, 2.6, 2.2]), None, "float64"),
    "fixed f0": (microfit.Model(), dict(alpha=0.15, f0=[0.8, 0.5, 0.3]),
                 {"f0": [0.8, 0.5, 0.3]}, "float64"),
    "float32": (microfit.Model(), dict(alpha=0.15, f0=[0.8, 0.5, 0.3]), None, "float32"),
    "near-mirror": (microfit.Model(), dict(alpha=0.02, f0=[0.9, 0.9, 0.9]), None, "float64"),
}


def _calibration_tables(model, truth, m, rows, noise, seed):
    """``m`` tables of ``rows`` samples with Gaussian noise of relative size ``noise``
    (sigma given; at 5 % a negative value is a 20-sigma event), around the specular peak and everywhere (a near-mirror needs rows near
    the reflection direction)."""
    rng = np.random.default_rng(seed)
    wi = uniform_hemisphere(rows, rng, min_elevation_deg=10.0)
    # Half the outgoing directions near the mirror direction, half uniform.
    mirror = wi * np.array([-1.0, -1.0, 1.0])
    near = mirror[: rows // 2] + 0.05 * rng.standard_normal((rows // 2, 3))
    near[:, 2] = np.abs(near[:, 2]) + 0.05
    near /= np.linalg.norm(near, axis=1, keepdims=True)
    wo = np.concatenate([near, uniform_hemisphere(rows - rows // 2, rng,
                                                  min_elevation_deg=10.0)])
    f = np.asarray(model.eval(model.params(**truth), wi, wo))
    sigma = noise * f
    return [microfit.MeasurementTable.from_arrays(
        wi, wo, f + sigma * rng.standard_normal(f.shape), sigma=sigma) for _ in range(m)]


def calibration(m=200, rows=400, noise=0.05):
    """The calibration table (markdown lines) and the number of coverages out of band.

    Per problem, the coverage pooled over its free entries must lie within 2 binomial
    standard errors of 0.6827 (``n`` = tables x entries); per entry, within 3.29 (the
    two-sided 0.1 % band: with ~40 entries a 2-SE band per entry would fail by chance in
    most runs)."""
    p = COVERAGE_1SD
    lines = [f"{m} tables of {rows} RGB rows per problem, Gaussian noise {noise:g} relative, "
             "sigma given, `loss=\"sigma\"` (the maximum-likelihood loss of Gaussian noise); "
             f"coverage = fraction of |z| < 1 (expected {p:.4f}). Band: 2 binomial SE of the "
             "problem's pooled coverage, 3.29 SE of each entry's.",
             "", "| problem | entry | converged | coverage | band | mean z | rms z |",
             "|---|---|---|---|---|---|---|"]
    failed = 0
    for index, (name, (model, truth, fixed, dtype)) in enumerate(PROBLEMS.items()):
        tables = _calibration_tables(model, truth, m, rows, noise, seed=index)
        fits = [fit_quiet(t, model, fix=fixed, dtype=dtype, loss="sigma")[0] for t in tables]
        conv = np.array([bool(f.converged) for f in fits])
        pooled = []
        for label in fits[0].covariance_names:
            z = np.array([_z(f, parse_label(label), truth) for f in fits])[conv]
            pooled.append(np.abs(z) < 1)
            failed += _row(lines, name, label, f"{conv.sum()}/{m}", pooled[-1], 3.29, z)
        failed += _row(lines, name, "**pooled**", "", np.concatenate(pooled), 2.0)
    lines.append(f"\n{failed} coverage(s) out of band")
    return lines, failed


def _row(lines, problem, entry, converged, covered, k, z=None):
    """One table row (``covered``: ``|z| < 1`` per fit); returns 1 if the coverage is
    outside ``k`` binomial SE."""
    n = len(covered)
    cover = float(np.mean(covered)) if n else float("nan")
    band = k * math.sqrt(COVERAGE_1SD * (1 - COVERAGE_1SD) / max(n, 1))
    ok = abs(cover - COVERAGE_1SD) <= band
    stats = ("", "") if z is None else (f"{np.mean(z):+.3f}", f"{np.sqrt(np.mean(z * z)):.3f}")
    lines.append(f"| {problem} | {entry} | {converged} | {cover:.3f}{'' if ok else ' **OUT**'} "
                 f"| +-{band:.3f} | {stats[0]} | {stats[1]} |")
    print(lines[-1], flush=True)
    return int(not ok)


def _z(result, label, truth):
    """The z-score of one free entry (a :class:`~microfit.params.Label`); rotation's error
    wrapped to (-pi/2, pi/2] (the BRDF is pi-periodic in it)."""
    est = np.asarray(result.params[label.name], float)
    se = np.asarray(result.stderr[label.name], float)
    true = np.broadcast_to(np.asarray(truth[label.name], float), est.shape)
    if label.index is not None:
        est, se, true = est[label.index], se[label.index], true[label.index]
    err = est - true
    if label.name == "rotation":
        err = (err + 0.5 * math.pi) % math.pi - 0.5 * math.pi
    return float(err / se)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recovery", action="store_true", help="only the recovery table")
    parser.add_argument("--calibration", action="store_true", help="only the calibration")
    parser.add_argument("--tables", type=int, default=200, help="tables per problem")
    args = parser.parse_args(argv)
    both = not (args.recovery or args.calibration)
    failed = 0
    sections = []
    if both or args.calibration:
        sections.append(("calibration.md", "Calibration per problem", calibration(m=args.tables)))
    if both or args.recovery:
        sections.append(("recovery_all.md", "Noise-free recovery, every valid configuration",
                         recovery()))
    for filename, title, (lines, n) in sections:
        failed += n
        text = [f"# {title} (`benchmarks/bench_configs.py`, {time.strftime('%Y-%m-%d')})", "",
                *lines]
        (RESULTS / filename).write_text("\n".join(text) + "\n", encoding="utf-8")
        print(f"wrote {RESULTS / filename}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
