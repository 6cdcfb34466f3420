"""The fit stress: synthetic tables with known truth, and the "converged but wrong" judge."""

from __future__ import annotations

import math
import time
import warnings

import numpy as np

from data_synth.noise import LogNormal
from microfit.frames import uniform_hemisphere
from microfit.params import parse_label

from ..progress import Progress
from ._grid import ABS_FLOOR, BOUND_TOL, FALSE_SE, NOISE_SIGMA, config_name, direction

__all__ = ["truth_table", "canonical_truth", "chi2_upper", "judge_fit", "fit_cases",
           "stress_fit"]

#: z-score of the chi-square quantile of the residual check (one-sided 1 - 1e-6).
Z_RESIDUAL = 4.753


def _geometry(kind, n, rng):
    """``(wi, wo)`` of a fit table: exactly ``n`` pairs, both directions 2+ degrees up."""

    def hemi(k):
        return uniform_hemisphere(k, rng)

    if kind == "random":
        return hemi(n), hemi(n)
    if kind == "in-plane":  # every wo in the plane of its wi (phi_o = phi_i or phi_i + pi)
        ti = np.radians(rng.uniform(0, 75, n))
        to = np.radians(rng.uniform(-88, 88, n))
        pi_ = np.zeros(n)
        return direction(np.degrees(ti), pi_), direction(np.degrees(np.abs(to)),
                                               np.where(to < 0, 0.0, 180.0))
    if kind == "backscatter":  # wi == wo
        w = hemi(n)
        return w, w.copy()
    if kind == "single-incidence":  # one wi (30 degrees), wo over the hemisphere
        return np.broadcast_to(direction(30.0, 0.0), (n, 3)).copy(), hemi(n)
    raise ValueError(kind)


def truth_table(model, truth, kind, n, seed):
    import jax

    from microfit.data import MeasurementTable

    rng = np.random.default_rng(seed)
    wi, wo = _geometry(kind, n, rng)
    with jax.enable_x64(True):
        p = model.params(**truth, dtype=jax.numpy.float64)
        f = np.asarray(model.eval(p, wi, wo), np.float64)
    y, _ = LogNormal(NOISE_SIGMA).apply(f, wi, wo, rng)
    return MeasurementTable.from_arrays(wi, wo, y)


def canonical_truth(model, truth):
    t = {k: np.asarray(v, np.float64) for k, v in truth.items()}
    if model.anisotropic:
        if t["alpha_x"] < t["alpha_y"]:
            t["alpha_x"], t["alpha_y"] = t["alpha_y"], t["alpha_x"]
            t["rotation"] = t["rotation"] + math.pi / 2
        t["rotation"] = math.pi / 2 - np.mod(math.pi / 2 - t["rotation"], math.pi)
    return t


def chi2_upper(dof, z=Z_RESIDUAL):
    """Wilson-Hilferty approximation of the chi-square quantile at standard-normal ``z``."""
    k = max(int(dof), 1)
    return k * (1 - 2 / (9 * k) + z * math.sqrt(2 / (9 * k))) ** 3


def judge_fit(result, model, truth, sigma=NOISE_SIGMA):
    """``(wrong, reasons, max_err_in_se)`` of a fit against its truth (see the module doc)."""
    t = canonical_truth(model, truth)
    d = result.diagnostics
    reasons = []
    worst_se = 0.0
    bound = set(d.at_bound or [])
    se_all = np.sqrt(np.clip(np.diag(result.covariance), 0, None))
    for i, label in enumerate(result.covariance_names):
        entry = parse_label(label)
        name, j = entry.name, entry.position
        value = np.atleast_1d(result.params[name])
        true = np.atleast_1d(np.broadcast_to(t[name], value.shape) if np.ndim(t[name])
                             else t[name])
        v, tv = float(value[j]), float(true[min(j, true.size - 1)])
        err = abs(v - tv)
        if name == "rotation":
            err = abs((v - tv + math.pi / 2) % math.pi - math.pi / 2)
        se = float(se_all[i]) if np.isfinite(se_all[i]) else float("nan")
        if label in bound:
            if err > BOUND_TOL:
                reasons.append(f"{label}={v:.6g} on a bound, truth {tv:.6g}")
            continue
        if not np.isfinite(se) or se <= 0:
            reasons.append(f"{label}: standard error {se}")
            continue
        worst_se = max(worst_se, err / se)
        if err > FALSE_SE * se and err > ABS_FLOOR:
            reasons.append(f"{label}={v:.6g} vs truth {tv:.6g}: {err / se:.1f} standard errors")
    n_res = d["n_samples"] * d["n_channels"]
    dof = max(n_res - d["n_free"], 1)
    chi2 = d["residual_rms"] ** 2 * n_res / sigma**2
    if not math.isfinite(chi2) or chi2 > chi2_upper(dof):
        reasons.append(f"residual chi2/dof = {chi2 / dof:.3g} (limit {chi2_upper(dof) / dof:.3g})")
    return bool(reasons), reasons, worst_se, chi2 / dof


def fit_cases(quick=False):
    """``(label, model, truth, geometry, n, init, fit kwargs)`` of the fit stress."""
    from microfit.model import Model

    iso = Model()
    rgb = [0.95, 0.64, 0.54]
    n = 256 if quick else 1000
    far = dict(alpha=0.9, f0=[0.05, 0.05, 0.05])
    cases = [
        ("far start (alpha x7, F0 /12)", iso, dict(alpha=0.1225, f0=rgb), "random", n,
         far, {}),
        ("far start (alpha / 100)", iso, dict(alpha=0.3, f0=rgb), "random", n,
         dict(alpha=0.003, f0=[0.9, 0.9, 0.9]), {}),
        ("alpha = 1e-3 (very smooth)", iso, dict(alpha=1e-3, f0=rgb), "random", n, None, {}),
        ("alpha = 1", iso, dict(alpha=1.0, f0=rgb), "random", n, None, {}),
        ("F0 = 0 and 1 (bounds)", iso, dict(alpha=0.2, f0=[0.0, 0.5, 1.0]), "random", n,
         None, {}),
        ("all samples in-plane", iso, dict(alpha=0.1225, f0=rgb), "in-plane", n, None, {}),
        ("only backscatter (wi = wo)", iso, dict(alpha=0.1225, f0=rgb), "backscatter", n,
         None, {}),
        ("single incidence angle", iso, dict(alpha=0.1225, f0=rgb), "single-incidence", n,
         None, {}),
        ("10 samples", iso, dict(alpha=0.1225, f0=rgb), "random", 10, None, {}),
    ]
    if quick:
        return cases
    cases += [("float32, far start", iso, dict(alpha=0.1225, f0=rgb), "random", n, far,
               dict(dtype="float32"))]
    aniso = Model(anisotropic=True)
    diffuse = Model(diffuse=True)
    truth_a = dict(alpha_x=0.36, alpha_y=0.0625, rotation=math.radians(30.0), f0=rgb)
    cases += [
        ("aniso ratio 5.8, far start", aniso, truth_a, "random", n,
         dict(alpha_x=0.05, alpha_y=0.05, rotation=0.0, f0=[0.5, 0.5, 0.5]), {}),
        ("aniso ratio 100", aniso, dict(alpha_x=0.5, alpha_y=0.005, rotation=-0.7, f0=rgb),
         "random", n, None, {}),
        ("aniso, in-plane", aniso, truth_a, "in-plane", n, None, {}),
        ("aniso, backscatter", aniso, truth_a, "backscatter", n, None, {}),
        ("aniso, single incidence", aniso, truth_a, "single-incidence", n, None, {}),
        ("aniso, 10 samples", aniso, truth_a, "random", 10, None, {}),
        ("diffuse, far start", diffuse, dict(alpha=0.36, f0=0.04, diffuse_albedo=[0.05, 0.2, 0.5]),
         "random", n, dict(alpha=0.002, f0=[0.5] * 3, diffuse_albedo=[0.9] * 3), {}),
        ("diffuse, single incidence", diffuse,
         dict(alpha=0.0225, f0=0.04, diffuse_albedo=[0.5, 0.05, 0.05]), "single-incidence", n,
         None, {}),
        ("float32, alpha = 1e-3", iso, dict(alpha=1e-3, f0=rgb), "random", n, None,
         dict(dtype="float32")),
        ("float32, in-plane", iso, dict(alpha=0.1225, f0=rgb), "in-plane", n, None,
         dict(dtype="float32")),
        ("solver dogleg, far start", iso, dict(alpha=0.1225, f0=rgb), "random", n, far,
         dict(solver="dogleg")),
        ("solver bfgs, far start", iso, dict(alpha=0.1225, f0=rgb), "random", n, far,
         dict(solver="bfgs")),
        ("loss robust", iso, dict(alpha=0.1225, f0=rgb), "random", n, None,
         dict(loss="robust")),
    ]
    ms = Model(multiscatter=True)
    cases += [
        ("multiscatter, alpha = 0.6, far start", ms, dict(alpha=0.6, f0=rgb), "random", n,
         dict(alpha=0.01, f0=[0.1] * 3), {}),
        ("multiscatter, backscatter", ms, dict(alpha=0.36, f0=rgb), "backscatter", n,
         None, {}),
    ]
    return cases


def _expand_f0(model, truth, n_channels=3):
    """Colour truths broadcast to the table's channels (a scalar F0 fits per channel)."""
    out = dict(truth)
    for k in ("f0", "diffuse_albedo"):
        if k in out:
            out[k] = np.broadcast_to(np.atleast_1d(np.asarray(out[k], np.float64)),
                                     (n_channels,)).copy()
    return out


def stress_fit(quick, counter, fit_rows, seed=0, progress=None):
    """Fit every case of :func:`fit_cases`; count the failures, one row per fit."""
    progress = progress or Progress(0, "fits", quiet=True)
    for k, case in enumerate(fit_cases(quick)):
        with progress.task(f"fit {case[0]}"):
            _stress_one_fit(k, case, counter, fit_rows, seed)


def _stress_one_fit(k, case, counter, fit_rows, seed):
    from microfit.fitting import fit

    label, model, truth, kind, n, init, kw = case
    truth3 = _expand_f0(model, truth)
    table = truth_table(model, truth3, kind, n, seed + 17 * k)
    fit_kw = dict(kw)
    if init is not None:
        fit_kw.update(init=init, starts=1)
    t0 = time.perf_counter()
    row = {"case": label, "model": config_name(model), "geometry": kind, "n": n,
           "kwargs": {k: v for k, v in fit_kw.items()}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            res = fit(table, model, **fit_kw)
        except Exception as exc:  # a crash is a finding, not a stop
            row.update(error=f"{type(exc).__name__}: {exc}", converged=None, wrong=None)
            counter.add("fit: raised", np.ones(1, bool), lambda _i: row)
            fit_rows.append(row)
            return
    wrong, reasons, worst_se, chi2dof = judge_fit(res, model, truth3)
    d = res.diagnostics
    row.update(converged=bool(d.converged), message=d.message, wrong=wrong,
               reasons=reasons, worst_err_se=worst_se, chi2_dof=chi2dof,
               steps=d.steps, wall_s=time.perf_counter() - t0,
               params={k: np.asarray(v).tolist() for k, v in res.params.items()},
               non_finite=not all(np.all(np.isfinite(np.asarray(v, np.float64)))
                                  for v in res.params.values()))
    counter.add("fit: non-finite parameters", np.array([row["non_finite"]]), lambda _i: row)
    counter.add("fit: converged=True but wrong",
                np.array([bool(d.converged) and wrong]), lambda _i: row)
    fit_rows.append(row)
