"""Posterior sampling of a fitted :class:`microfit.Model` with emcee.

The affine-invariant ensemble sampler of Goodman & Weare (2010), as implemented by emcee
(Foreman-Mackey et al. 2013), explores the posterior of the free parameters. All walkers of
one emcee call are evaluated by a single jitted, vmapped JAX log-probability
(``vectorize=True``): the per-channel residuals come from the least-squares residual of
:mod:`microfit.fitting.lsq` (so the likelihood matches the fit's loss exactly) and are reduced per
channel as 1-D sums. The executable is compiled once per configuration and table shape
(:data:`COMPILE_STATS` counts compilations); emcee's half-ensemble batches are evaluated in
blocks of a fixed size, so the whole run, the initial state included, uses one shape.

Parameter space
    The sampler works on the constrained parameters themselves, with hard bounds: a proposal
    outside the bounds has log-probability ``-inf``. So the default prior, "uniform within
    the bounds", needs no Jacobian; sampling the unconstrained ``z`` of the MINUIT transforms
    (:mod:`microfit.params`) would need the log-Jacobian ``log|dp/dz|``, which diverges at the
    bounds of that periodic map. The rotation of an anisotropic model (pi-periodic) is
    sampled in the window ``[r - pi/2, r + pi/2]`` centred on the least-squares value ``r``,
    and, when ``alpha_x``, ``alpha_y`` and ``rotation`` are all free, ``alpha_x >= alpha_y``
    (``(ax, ay, r)`` and ``(ay, ax, r + pi/2)`` are the same BRDF): the two restrictions
    select one copy of the otherwise periodic, label-switching posterior.

Likelihood
    With the per-sample, per-channel residual ``r`` of the loss (:mod:`microfit.fitting.losses`;
    for the default ``"log"`` loss the log residual, divided by the relative ``sigma / y`` of
    the table when it carries ``sigma``) and a residual scale ``s``:

    * ``"gaussian"``: ``log L = -sum(r^2) / (2 s^2) - n log s``;
    * ``"student-t"`` with ``df = nu``: ``log L = -(nu + 1)/2 sum(log(1 + r^2/(nu s^2))) - n log s``
      (heavy tails for outliers; the default for a fit with the ``"robust"`` loss).

    ``s = 1`` when the table's sigma is used (``sigma="table"``), a known value
    (``sigma=0.03``), or a nuisance parameter sampled with the model parameters
    (``sigma="nuisance"``, Jeffreys prior ``1/s``): the residual scale when the table has no
    sigma, a sigma-inflation factor when it has.

Convergence
    The integrated autocorrelation time ``tau`` of every parameter is estimated with emcee's
    implementation of Sokal's automatic window (Sokal 1997; ``c = 5``). The run stops when the
    chain is longer than ``tau_factor`` (50) times the largest ``tau``, or at the step cap;
    the burn-in is ``2 max(tau)`` and the thinning ``min(tau) / 2``, as emcee's documentation
    recommends. A chain that did not converge is never reported
    silently: :class:`~microfit.fitting.lsq.ConvergenceWarning` is raised as a warning and
    ``diagnostics["converged"]`` is false.

Precision
    ``dtype="float64"`` (default) or ``"float32"`` for the BRDF inside the log-probability;
    float32 runs about 2-3x faster on XLA:CPU, its log-probabilities differ from float64 by a
    few 1e-3 (``benchmarks/results/posterior.md``), far below the posterior's scale of 1.

Nothing lost
    With ``chain_path`` the chain (every step, the log-probabilities, the acceptance counts
    and emcee's random state) is written atomically to an ``.npz`` file, periodically, at the
    end and when the run is interrupted; calling again with the same arguments resumes from
    it, bit for bit as if never interrupted.

References
----------
J. Goodman, J. Weare, "Ensemble samplers with affine invariance", Comm. App. Math. Comp. Sci.
5(1), 65-80, 2010.
D. Foreman-Mackey, D. W. Hogg, D. Lang, J. Goodman, "emcee: The MCMC Hammer", PASP 125, 306,
2013.
A. D. Sokal, "Monte Carlo Methods in Statistical Mechanics: Foundations and New Algorithms",
in Functional Integration, Springer, 1997 (integrated autocorrelation time, automatic window).
H. Jeffreys, *Theory of Probability*, 1961 (the ``1/s`` prior of a scale).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import time
import warnings
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..data import MeasurementTable
from ..model import Model
from ..params import SPECS, to_unconstrained
from ..roughness import alpha_to_roughness
from . import lsq as _lsq
from .lsq import ConvergenceWarning, Layout

__all__ = [
    "sample_posterior",
    "Posterior",
    "LIKELIHOODS",
    "PRIORS",
    "CHAIN_FORMAT",
    "COMPILE_STATS",
]

LIKELIHOODS = ("gaussian", "student-t")
PRIORS = ("uniform", "log-uniform", "normal")

#: Format tag of the saved chain (``.npz``).
CHAIN_FORMAT = "microfit.chain/1"

#: Name and bounds of the nuisance residual scale.
NUISANCE = "sigma"
_NUISANCE_BOUNDS = (1e-6, 1e3)

#: Parameters whose bound transform is logarithmic: their log-uniform prior's lower bound is
#: that of the transform (``k`` may be 0 otherwise).
_LOG_LOWER = 1e-4

#: Quantiles of the summary (``q05``, ``q16``, ``q84``, ``q95``).
QUANTILES = {"q05": 0.05, "q16": 0.16, "q84": 0.84, "q95": 0.95}

#: Compilations of the log-probability (count and seconds), for tests and diagnostics.
COMPILE_STATS = {"count": 0, "seconds": 0.0}
_COMPILED = {}


# ---------------------------------------------------------------------- jitted core
def _to_z(layout, theta):
    """Constrained entries -> the unconstrained vector of :class:`Layout` (scalar work)."""
    parts = [jnp.atleast_1d(to_unconstrained(name, value))
             for name, value in layout.split(theta).items()]
    return jnp.concatenate(parts)


def _log_prob_one(t, args, bounds, prior, lik, *, model, layout, loss, likelihood, nuisance,
                  ordered):
    """Log-posterior of one position ``t`` (constrained entries, then the nuisance scale).

    ``args`` are the data of :func:`microfit.fitting.lsq._data_args` (residual normalisation 1),
    ``bounds = (lo, hi)``, ``prior = (log_uniform_mask, normal_mask, mu, 1/sd)``,
    ``lik = (df, known scale, number of residuals)``. Outside the bounds, or where the value
    is not finite, ``-inf``.
    """
    lo, hi = bounds
    log_uniform, normal, mu, inv_sd = prior
    df, s_known, n_res = lik
    k = layout.size
    inside = jnp.all((t >= lo) & (t <= hi))
    if ordered is not None:
        inside = inside & (t[ordered[0]] >= t[ordered[1]])
    tc = jnp.clip(t, lo, hi)  # keeps the BRDF finite; the position is rejected anyway
    res = _lsq._residual_fn(model, layout, loss, _to_z(layout, tc[:k]), args)
    s = tc[k] if nuisance else s_known
    # Per-channel 1-D sums; the scalar factors are per walker, never per sample.
    if likelihood == "gaussian":
        loglike = -0.5 / (s * s) * sum(jnp.sum(r * r) for r in res)
    else:
        c = 1.0 / (df * s * s)
        loglike = -0.5 * (df + 1.0) * sum(jnp.sum(jnp.log1p(c * (r * r))) for r in res)
    loglike = loglike - n_res * jnp.log(s)
    logprior = -jnp.sum(jnp.where(log_uniform, jnp.log(jnp.where(log_uniform, tc, 1.0)), 0.0))
    logprior = logprior - 0.5 * jnp.sum(jnp.where(normal, ((tc - mu) * inv_sd) ** 2, 0.0))
    out = loglike + logprior
    return jnp.where(inside & jnp.isfinite(out), out, -jnp.inf)


_STATIC = ("model", "layout", "loss", "likelihood", "nuisance", "ordered")


@partial(jax.jit, static_argnames=_STATIC)
def _log_prob(theta, args, bounds, prior, lik, **static):
    """:func:`_log_prob_one` of every row of ``theta`` (``(B, P)``), in one vmapped call."""
    return jax.vmap(lambda t: _log_prob_one(t, args, bounds, prior, lik, **static))(theta)


def _compile(jitted, static, *dynamic):
    """The AOT executable of ``jitted`` for these static values and argument shapes (cached).

    Returning the executable (rather than calling through a cache on every call, as
    :func:`microfit.fitting._compile.call` does) keeps the per-call cost of emcee's many small
    calls at the executable's own dispatch.
    """
    from ._compile import compiled

    return compiled(jitted, static, *dynamic, cache=_COMPILED, stats=COMPILE_STATS)


class _BatchedLogProb:
    """emcee's ``log_prob_fn`` with ``vectorize=True``: ``(n, P)`` positions -> ``(n,)``.

    Rows are evaluated in blocks of ``batch`` (the last one padded), so every call, whatever
    ``n``, runs the one compiled executable: emcee asks for half the ensemble per call and
    for all of it once, at the start.
    """

    def __init__(self, compiled, dynamic, batch, dtype):
        self.compiled = compiled
        self.dynamic = dynamic
        self.batch = int(batch)
        self.dtype = dtype
        self.calls = 0
        self.seconds = 0.0

    def __call__(self, coords):
        coords = np.asarray(coords, dtype=np.float64)
        if coords.ndim != 2:
            raise ValueError(f"positions must have shape (n, P), got {coords.shape}")
        t0 = time.perf_counter()
        n, b = coords.shape[0], self.batch
        out = np.empty(n)
        with jax.enable_x64(True):
            for start in range(0, n, b):
                block = coords[start : start + b]
                m = block.shape[0]
                if m < b:
                    block = np.concatenate([block, np.repeat(block[-1:], b - m, axis=0)])
                lp = self.compiled(jnp.asarray(block, self.dtype), *self.dynamic)
                out[start : start + m] = np.asarray(lp, dtype=np.float64)[:m]
        self.calls += 1
        self.seconds += time.perf_counter() - t0
        return out


# ---------------------------------------------------------------------- the problem
@dataclass
class _Problem:
    """Everything static about one posterior: entries, bounds, priors, likelihood, data."""

    model: Model
    layout: Layout
    loss: str
    likelihood: str
    sigma_mode: str
    nuisance: bool
    df: float
    s_known: float
    labels: tuple
    lo: np.ndarray
    hi: np.ndarray
    log_uniform: np.ndarray
    normal: np.ndarray
    mu: np.ndarray
    sd: np.ndarray
    ordered: tuple | None
    fixed: dict
    n_res: int
    prior_doc: dict
    dtype: object
    args: tuple = field(repr=False, default=())

    @property
    def ndim(self):
        return len(self.labels)

    def inside(self, theta):
        """Which rows of ``theta`` lie inside the prior's support (numpy, float64)."""
        ok = np.all((theta >= self.lo) & (theta <= self.hi), axis=-1)
        if self.ordered is not None:
            ok &= theta[..., self.ordered[0]] >= theta[..., self.ordered[1]]
        return ok


def _entry_bounds(name):
    spec = SPECS[name]
    return spec.lower, spec.upper


def _as_channel_array(value, size, what):
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        return np.full(size, float(arr))
    arr = arr.ravel()
    if arr.size != size:
        raise ValueError(f"{what}: expected a scalar or {size} values, got {arr.size}")
    return arr


def _parse_prior(prior, names, sizes, entry_lo, entry_hi):
    """Priors per entry: bounds, masks and Gaussian moments; raises for bad specs."""
    n = len(entry_lo)
    lo, hi = entry_lo.copy(), entry_hi.copy()
    log_uniform = np.zeros(n, bool)
    normal = np.zeros(n, bool)
    mu, sd = np.zeros(n), np.ones(n)
    doc = {}
    prior = dict(prior or {})
    unknown = sorted(set(prior) - set(names))
    if unknown:
        raise ValueError(
            f"prior for {', '.join(map(repr, unknown))}: not a free parameter; free: "
            + ", ".join(names)
        )
    start = 0
    for name, size in zip(names, sizes):
        sl = slice(start, start + size)
        start += size
        spec = prior.get(name, "log-uniform" if name == NUISANCE else "uniform")
        if isinstance(spec, str):
            kind, numbers = spec, ()
        elif isinstance(spec, (tuple, list)) and spec and isinstance(spec[0], str):
            kind, numbers = spec[0], tuple(spec[1:])
        else:
            raise ValueError(
                f"prior for {name!r}: expected 'uniform', 'log-uniform', ('uniform', lo, hi), "
                f"('log-uniform', lo, hi) or ('normal', mean, sd), got {spec!r}"
            )
        if kind not in PRIORS:
            raise ValueError(f"prior for {name!r}: unknown kind {kind!r}; valid: "
                             + ", ".join(map(repr, PRIORS)))
        if kind in ("uniform", "log-uniform"):
            if numbers:
                if len(numbers) != 2:
                    raise ValueError(f"prior for {name!r}: ({kind!r}, lower, upper) expected")
                a = _as_channel_array(numbers[0], size, f"prior for {name!r} lower")
                b = _as_channel_array(numbers[1], size, f"prior for {name!r} upper")
                if np.any(a >= b):
                    raise ValueError(f"prior for {name!r}: lower {a} must be below upper {b}")
                if np.any(a < lo[sl] - 1e-12) or np.any(b > hi[sl] + 1e-12):
                    raise ValueError(
                        f"prior for {name!r}: [{a}, {b}] exceeds the parameter's bounds "
                        f"[{lo[sl]}, {hi[sl]}]"
                    )
                lo[sl], hi[sl] = a, b
            if kind == "log-uniform":
                if name == "rotation":
                    raise ValueError("prior for 'rotation': log-uniform needs a positive range")
                lo[sl] = np.maximum(lo[sl], _LOG_LOWER if name != NUISANCE else lo[sl])
                log_uniform[sl] = True
            doc[name] = {"kind": kind, "lower": lo[sl].tolist(), "upper": hi[sl].tolist()}
        else:
            if len(numbers) != 2:
                raise ValueError(f"prior for {name!r}: ('normal', mean, sd) expected")
            m = _as_channel_array(numbers[0], size, f"prior for {name!r} mean")
            s = _as_channel_array(numbers[1], size, f"prior for {name!r} sd")
            if np.any(~np.isfinite(s)) or np.any(s <= 0):
                raise ValueError(f"prior for {name!r}: sd must be positive, got {s}")
            normal[sl], mu[sl], sd[sl] = True, m, s
            doc[name] = {"kind": "normal", "mean": m.tolist(), "sd": s.tolist(),
                         "truncated_to": [lo[sl].tolist(), hi[sl].tolist()]}
    return lo, hi, log_uniform, normal, mu, sd, doc


def _table_digest(table):
    h = hashlib.sha256()
    for a in (table.wi, table.wo, table.values, table.sigma, table.weight):
        if a is not None:
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _problem(table, model, fit_result, loss, fixed, prior, likelihood, sigma, df, log_floor,
             dtype):
    free = [n for n in model.param_names if n not in fixed]
    sizes = tuple(table.n_channels if SPECS[n].colour else 1 for n in free)
    layout = Layout(tuple(free), sizes)
    if layout.size == 0:
        raise ValueError("every parameter is fixed: nothing to sample")
    residual_loss = "log" if loss == "robust" else loss
    if likelihood is None:
        likelihood = "student-t" if loss == "robust" else "gaussian"
    if likelihood not in LIKELIHOODS:
        raise ValueError(f"unknown likelihood {likelihood!r}; valid: "
                         + ", ".join(map(repr, LIKELIHOODS)))
    if not (isinstance(df, (int, float)) and df > 0 and math.isfinite(df)):
        raise ValueError(f"df must be a positive number, got {df!r}")

    s_known = 1.0
    if sigma is None:
        sigma_mode = "table" if table.sigma is not None else "nuisance"
    elif isinstance(sigma, str):
        if sigma not in ("table", "nuisance"):
            raise ValueError(f"sigma must be None, 'table', 'nuisance' or a positive number, "
                             f"got {sigma!r}")
        sigma_mode = sigma
        if sigma == "table" and table.sigma is None:
            raise ValueError("sigma='table' but the table has no sigma column; use "
                             "sigma='nuisance' or a known value")
    else:
        s_known = float(sigma)
        if not (math.isfinite(s_known) and s_known > 0):
            raise ValueError(f"sigma must be positive, got {sigma!r}")
        sigma_mode = "known"
    nuisance = sigma_mode == "nuisance"

    # Entries: bounds per entry, the rotation window centred on the fit.
    entry_lo, entry_hi = [], []
    for name, size in zip(layout.names, sizes):
        a, b = _entry_bounds(name)
        if name == "rotation":
            r = float(fit_result.params["rotation"])
            a, b = r - 0.5 * math.pi, r + 0.5 * math.pi
        entry_lo += [a] * size
        entry_hi += [b] * size
    names, psizes = list(layout.names), list(sizes)
    labels = list(layout.labels)
    if nuisance:
        entry_lo.append(_NUISANCE_BOUNDS[0])
        entry_hi.append(_NUISANCE_BOUNDS[1])
        names.append(NUISANCE)
        psizes.append(1)
        labels.append(NUISANCE)
    lo, hi, log_uniform, normal, mu, sd, doc = _parse_prior(
        prior, names, psizes, np.array(entry_lo, float), np.array(entry_hi, float))
    ordered = None
    if {"alpha_x", "alpha_y", "rotation"} <= set(layout.names):
        ordered = (labels.index("alpha_x"), labels.index("alpha_y"))

    jdtype = jnp.float64 if dtype == "float64" else jnp.float32
    with jax.enable_x64(True):
        args = _lsq._data_args(table, residual_loss, fixed, log_floor, None, jdtype)
        args = args[:-1] + (jnp.asarray(1.0, jdtype),)  # no 1/sqrt(N C): a log-likelihood
    weight_rows = table.n_samples if table.weight is None else int(np.sum(table.weight > 0))
    return _Problem(
        model=model, layout=layout, loss=residual_loss, likelihood=likelihood,
        sigma_mode=sigma_mode, nuisance=nuisance, df=float(df), s_known=s_known,
        labels=tuple(labels), lo=lo, hi=hi, log_uniform=log_uniform, normal=normal, mu=mu,
        sd=sd, ordered=ordered, fixed=fixed, n_res=weight_rows * table.n_channels,
        prior_doc=doc, dtype=jdtype, args=args,
    )


def _batched(problem, batch):
    """Compile (or fetch) the log-probability for ``problem`` and wrap it for emcee."""
    dt = problem.dtype
    with jax.enable_x64(True):
        to = partial(jnp.asarray, dtype=dt)
        dynamic = (
            problem.args,
            (to(problem.lo), to(problem.hi)),
            (jnp.asarray(problem.log_uniform), jnp.asarray(problem.normal), to(problem.mu),
             to(1.0 / problem.sd)),
            (to(problem.df), to(problem.s_known), to(float(problem.n_res))),
        )
        static = dict(model=problem.model, layout=problem.layout, loss=problem.loss,
                      likelihood=problem.likelihood, nuisance=problem.nuisance,
                      ordered=problem.ordered)
        example = jnp.zeros((batch, problem.ndim), dt)
        compiled = _compile(_log_prob, static, example, *dynamic)
    return _BatchedLogProb(compiled, dynamic, batch, dt)


# ---------------------------------------------------------------------- initialisation
def _centre_and_cov(problem, fit_result):
    """The least-squares point and covariance of the sampled entries (nuisance included)."""
    k = problem.layout.size
    centre = np.empty(problem.ndim)
    start = 0
    for name, size in zip(problem.layout.names, problem.layout.sizes):
        centre[start : start + size] = np.atleast_1d(np.asarray(fit_result.params[name], float))
        start += size
    cov = np.full((problem.ndim, problem.ndim), np.nan)
    names = list(fit_result.covariance_names)
    src = np.asarray(fit_result.covariance, dtype=float)
    for i, li in enumerate(problem.labels[:k]):
        for j, lj in enumerate(problem.labels[:k]):
            if li in names and lj in names and src.shape == (len(names), len(names)):
                cov[i, j] = src[names.index(li), names.index(lj)]
    if problem.nuisance:
        # Residual scale of the fit: its objective is the mean square of the same residual.
        rss = fit_result.diagnostics.get("objective")
        n = problem.n_res
        s_hat = math.sqrt(rss * n / max(n - k, 1)) if rss and math.isfinite(rss) else 1.0
        centre[k] = min(max(s_hat, 2 * _NUISANCE_BOUNDS[0]), 0.5 * _NUISANCE_BOUNDS[1])
        cov[k, :] = cov[:, k] = 0.0
        cov[k, k] = (centre[k] / math.sqrt(2.0 * n)) ** 2
    return centre, cov


def _initial_positions(problem, fit_result, walkers, rng, log_prob, init_scale):
    """Walkers drawn from the Laplace approximation, inside the prior's support, and their
    log-probabilities (``(walkers, P)``, ``(walkers,)``)."""
    centre, cov = _centre_and_cov(problem, fit_result)
    width = problem.hi - problem.lo
    diag = np.diag(cov).copy()
    fallback = 1e-3 * np.minimum(width, np.maximum(np.abs(centre), 1e-3))
    bad = ~np.isfinite(diag) | (diag <= 0)
    cov_use = np.where(np.isfinite(cov), cov, 0.0)
    cov_use[bad, :] = cov_use[:, bad] = 0.0
    cov_use[bad, bad] = fallback[bad] ** 2
    try:
        chol = np.linalg.cholesky(cov_use + 1e-12 * np.diag(np.diag(cov_use)))
    except np.linalg.LinAlgError:
        chol = np.diag(np.sqrt(np.diag(cov_use)))
    # Centres on a bound (or a rotation/axis constraint) are nudged inside first.
    centre = np.clip(centre, problem.lo + 1e-9 * width, problem.hi - 1e-9 * width)
    if problem.ordered is not None and centre[problem.ordered[0]] < centre[problem.ordered[1]]:
        centre[problem.ordered[0]] = centre[problem.ordered[1]]
    out, out_lp = np.empty((0, problem.ndim)), np.empty(0)
    scale = float(init_scale)
    for attempt in range(200):
        draw = centre + scale * rng.standard_normal((4 * walkers, problem.ndim)) @ chol.T
        draw = draw[problem.inside(draw)][: walkers - len(out)]
        if draw.size:
            lp = log_prob(draw)
            out = np.concatenate([out, draw[np.isfinite(lp)]])
            out_lp = np.concatenate([out_lp, lp[np.isfinite(lp)]])
        if len(out) == walkers:
            return out, out_lp
        if attempt % 20 == 19:
            scale *= 0.5
    raise RuntimeError(
        f"could not place {walkers} walkers with a finite posterior around the least-squares "
        f"solution (got {len(out)}); check the fit and the priors"
    )


# ---------------------------------------------------------------------- the chain file
def _fingerprint(problem, table, walkers, dtype):
    return {
        "model": repr(problem.model),
        "labels": list(problem.labels),
        "walkers": int(walkers),
        "loss": problem.loss,
        "likelihood": problem.likelihood,
        "df": problem.df if problem.likelihood == "student-t" else None,
        "sigma": problem.sigma_mode,
        "sigma_known": problem.s_known if problem.sigma_mode == "known" else None,
        "priors": problem.prior_doc,
        "fixed": {k: np.asarray(v).tolist() for k, v in problem.fixed.items()},
        "table": {"n_samples": table.n_samples, "channels": list(table.channels),
                  "digest": _table_digest(table)},
        "dtype": dtype,
    }


def _save_chain(path, chain, log_prob, accepted, random_state, meta):
    from ..io._atomic import atomic_write

    name, keys, pos, has_gauss, cached = random_state
    buf = io.BytesIO()
    np.savez(
        buf,
        chain=chain,
        log_prob=log_prob,
        accepted=accepted,
        rng_keys=np.asarray(keys, dtype=np.uint32),
        rng_pos=np.int64(pos),
        rng_has_gauss=np.int64(has_gauss),
        rng_cached_gaussian=np.float64(cached),
        meta=np.array(json.dumps(dict(meta, rng=name))),
    )
    atomic_write(path, buf.getvalue(), force=True)


def _load_chain(path, fingerprint):
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            stored = {k: data[k] for k in ("chain", "log_prob", "accepted", "rng_keys",
                                           "rng_pos", "rng_has_gauss", "rng_cached_gaussian")}
    except (OSError, KeyError, ValueError) as err:
        raise ValueError(f"{path}: not a readable {CHAIN_FORMAT} chain file ({err})") from None
    if meta.get("format") != CHAIN_FORMAT:
        raise ValueError(f"{path}: not a {CHAIN_FORMAT} chain file (format {meta.get('format')!r})")
    saved = meta.get("fingerprint", {})
    for key, value in fingerprint.items():
        if json.dumps(saved.get(key), sort_keys=True) != json.dumps(value, sort_keys=True):
            raise ValueError(
                f"{path}: the saved chain belongs to a different problem ({key} differs: saved "
                f"{saved.get(key)!r}, now {value!r}); use another chain path or delete the file"
            )
    state = (meta["rng"], stored["rng_keys"], int(stored["rng_pos"]),
             int(stored["rng_has_gauss"]), float(stored["rng_cached_gaussian"]))
    return stored["chain"], stored["log_prob"], stored["accepted"], state, meta


# ---------------------------------------------------------------------- the run
def _integrated_time(chain):
    """emcee's integrated autocorrelation time (Sokal's window, ``c = 5``) of every column."""
    import emcee

    if len(chain) < 2:
        return np.full(chain.shape[-1], np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):  # a walker that never moved: NaN
        return emcee.autocorr.integrated_time(chain, c=5, tol=0, quiet=True)


def _run_ensemble(log_prob, start, *, labels, walkers, steps, seed, progress, chain_path,
                  fingerprint, tau_factor, check_every, save_every):
    """Run emcee's ensemble sampler until convergence or ``steps``; save and resume.

    ``log_prob`` is a vectorised log-probability (``(n, P)`` -> ``(n,)``), ``start()`` gives
    the initial positions of a fresh run. Returns a dict with the whole chain, its
    log-probabilities, acceptance fractions, ``tau`` and the convergence flag. ``start()``
    returns ``(positions, log_probs)`` (``log_probs`` None: emcee computes them).
    """
    import emcee
    from emcee.pbar import get_progress_bar

    ndim = len(labels)
    size = steps
    accepted = np.zeros(walkers, dtype=np.int64)
    resumed = 0
    random_state = np.random.RandomState(seed).get_state()
    old = None
    if chain_path is not None and Path(chain_path).exists():
        old, old_lp, old_acc, random_state, _ = _load_chain(chain_path, fingerprint)
        resumed = len(old)
        size = max(steps, resumed)
    chain = np.empty((size, walkers, ndim))
    lps = np.empty((size, walkers))
    if old is not None:
        chain[:resumed], lps[:resumed], accepted[:] = old, old_lp, old_acc
        state = emcee.State(old[-1], log_prob=old_lp[-1], random_state=random_state)
    else:
        positions, log_probs = start()
        state = emcee.State(positions, log_prob=log_probs, random_state=random_state)
    n = resumed
    meta = {"format": CHAIN_FORMAT, "fingerprint": fingerprint, "seed": int(seed)}

    def save():
        if chain_path is not None and n > 0:
            _save_chain(chain_path, chain[:n], lps[:n], accepted, random_state, meta)

    def check(length):
        tau = _integrated_time(chain[:length])
        ok = bool(length >= 2 and np.all(np.isfinite(tau)) and length > tau_factor * np.max(tau))
        return ok, tau

    converged, tau = check(n)
    if n < steps and not converged:
        sampler = emcee.EnsembleSampler(walkers, ndim, log_prob, vectorize=True)
        previous = np.array(state.coords)
        last_save = time.perf_counter()
        completed = False
        try:
            with get_progress_bar(progress, steps - n) as bar:
                for new in sampler.sample(state, iterations=steps - n, store=False,
                                          skip_initial_state_check=resumed > 0):
                    chain[n], lps[n] = new.coords, new.log_prob
                    # A stretch move never proposes the current position: moved = accepted.
                    accepted += np.any(new.coords != previous, axis=1)
                    previous = np.array(new.coords)
                    random_state = sampler.random_state  # after a complete step
                    n += 1
                    bar.update(1)
                    if n % check_every == 0:
                        converged, tau = check(n)
                        if hasattr(bar, "set_postfix"):
                            bar.set_postfix(tau=f"{np.max(tau):.1f}",
                                            needs=int(tau_factor * np.max(tau)) + 1)
                        if converged:
                            break
                        if time.perf_counter() - last_save >= save_every:
                            save()
                            last_save = time.perf_counter()
            completed = True
        finally:
            if not completed:  # interrupted: keep every step taken (atomically)
                save()
        converged, tau = check(n)
    save()
    return {"chain": chain[:n], "log_prob": lps[:n], "n": n, "resumed": resumed,
            "acceptance": accepted / max(n, 1), "tau": tau, "converged": converged,
            "walkers": walkers}


def _reduce(run, labels, tau_factor, chain_path):
    """Burn-in ``2 max(tau)``, thinning ``min(tau) / 2``, the flat chain, and warnings."""
    n, tau, acc = run["n"], run["tau"], run["acceptance"]
    finite = bool(np.all(np.isfinite(tau)))
    burn = int(math.ceil(2.0 * np.max(tau))) if finite else n // 2
    if burn >= n:
        burn = n // 2
    thin = max(1, int(0.5 * np.min(tau))) if finite else 1
    flat = run["chain"][burn::thin].reshape(-1, len(labels))
    warn = []
    if not run["converged"]:
        worst = int(np.nanargmax(tau)) if np.any(np.isfinite(tau)) else 0
        need = int(tau_factor * tau[worst]) + 1 if np.isfinite(tau[worst]) else "more"
        warn.append(
            f"posterior chain not converged: {n} steps is not more than {tau_factor:g} "
            f"autocorrelation times (tau = {tau[worst]:.1f} steps for {labels[worst]}, so "
            f"about {need} steps are needed); raise steps "
            + ("(the run resumes from chain_path)" if chain_path else
               "(pass chain_path to keep and resume the chain)")
        )
    mean_acc = float(np.mean(acc))
    if n > 0 and not 0.1 <= mean_acc <= 0.8:
        warn.append(f"mean acceptance fraction {mean_acc:.3f} is outside [0.1, 0.8]")
    stuck = int(np.sum(acc < 0.02)) if n >= 100 else 0
    if stuck:
        warn.append(f"{stuck} of {run['walkers']} walkers accepted fewer than 2 % of their "
                    "proposals (stuck walkers bias the posterior)")
    return flat, burn, thin, warn


# ---------------------------------------------------------------------- summaries
def _stats(samples):
    """Median, mean, std and the 5/16/84/95 % quantiles along axis 0 (lists for colours)."""
    samples = np.asarray(samples, dtype=np.float64)
    out = {
        "median": np.median(samples, axis=0),
        "mean": np.mean(samples, axis=0),
        "std": np.std(samples, axis=0, ddof=1) if len(samples) > 1 else np.zeros(samples.shape[1:]),
    }
    for key, q in QUANTILES.items():
        out[key] = np.quantile(samples, q, axis=0)
    return {k: (v.tolist() if np.ndim(v) else float(v)) for k, v in out.items()}


# ---------------------------------------------------------------------- the result
@dataclass
class Posterior:
    """Samples of the posterior of a model's free parameters, with summaries and diagnostics.

    Attributes
    ----------
    summary : dict
        ``{NAME: {"median", "mean", "std", "q05", "q16", "q84", "q95"}}`` for every free
        parameter and its derived ones, keyed like :attr:`FitResult.params` (``alpha_x``,
        ``alpha_y`` also for isotropic models, perceptual ``roughness``...; lists for colour
        parameters). Fixed parameters have no entry. What :attr:`FitResult.posterior` and the
        JSON export's ``parameters.NAME.posterior`` hold.
    diagnostics : dict
        JSON-able: ``tau`` per entry, ``acceptance_fraction``, ``n_steps``, ``burn_in``,
        ``thin``, ``converged``, ``warnings``, the likelihood, priors, timings; ``nuisance``
        holds the summary of the residual scale when it was sampled.
    chain : ndarray (M, P)
        The flat chain after burn-in and thinning, constrained values, columns ``labels``.
    labels : tuple of str
        Column labels (``"alpha"``, ``"f0[0]"``, ..., ``"sigma"`` for the nuisance scale).
    full_chain : ndarray (n_steps, walkers, P)
        Every step of every walker.
    log_probs : ndarray (n_steps, walkers)
    tau : ndarray (P,)
        Integrated autocorrelation times, in steps.
    fit_result : FitResult
        The least-squares fit the walkers started from.
    log_prob : callable
        The batched log-posterior, ``(n, P)`` positions -> ``(n,)`` (what emcee called).
    """

    summary: dict
    diagnostics: dict
    chain: np.ndarray
    labels: tuple
    full_chain: np.ndarray
    log_probs: np.ndarray
    tau: np.ndarray
    burn_in: int
    thin: int
    fit_result: object
    model: Model
    fixed: dict
    layout: Layout
    log_prob: object = field(repr=False, default=None)

    @property
    def converged(self) -> bool:
        return bool(self.diagnostics.get("converged", False))

    @property
    def acceptance_fraction(self) -> float:
        return float(self.diagnostics.get("acceptance_fraction", float("nan")))

    def samples(self, name=None):
        """Flat samples of one parameter (free or derived), or the flat chain (``name=None``).

        Shapes: ``(M,)`` for scalars, ``(M, C)`` for colour parameters.
        """
        if name is None:
            return self.chain
        if name == NUISANCE and NUISANCE in self.labels:
            return self.chain[:, self.labels.index(NUISANCE)]
        derived = _derived_source(self.model, name)
        if derived is not None:
            src, conv = derived
            values = self.samples(src)
            if conv is None:
                return values
            with jax.enable_x64(True):
                return np.asarray(alpha_to_roughness(values, conv), dtype=np.float64)
        if name not in self.layout.names:
            known = list(self.summary) + ([NUISANCE] if NUISANCE in self.labels else [])
            raise KeyError(f"{name!r} was not sampled; sampled: {', '.join(known)}")
        idx = [i for i, entry in enumerate(self.layout.entry_names) if entry == name]
        values = self.chain[:, idx]
        return values if SPECS[name].colour else values[:, 0]

    def interval(self, name, level=0.9):
        """The equal-tailed ``level`` credible interval of a parameter: ``(lower, upper)``."""
        if not 0 < level < 1:
            raise ValueError(f"level must be in (0, 1), got {level!r}")
        values = self.samples(name)
        tail = 0.5 * (1.0 - level)
        return np.quantile(values, tail, axis=0), np.quantile(values, 1.0 - tail, axis=0)

    def param_draws(self, n=200, seed=0):
        """``n`` posterior draws as a list of :meth:`Model.eval` parameter dicts (fixed ones
        included), e.g. to draw credible bands of the BRDF."""
        rng = np.random.default_rng(seed)
        rows = rng.choice(len(self.chain), size=min(n, len(self.chain)), replace=False)
        out = []
        for row in self.chain[rows]:
            params = {k: np.asarray(v, float) for k, v in self.fixed.items()}
            for name, value in self.layout.split(row[: self.layout.size]).items():
                params[name] = np.asarray(value, float)
            out.append(params)
        return out


def _derived_source(model, name):
    """``(source parameter, roughness convention or None)`` of a derived name, else None."""
    conv = model.roughness_convention
    if not model.anisotropic:
        if name in ("alpha_x", "alpha_y"):
            return "alpha", None
        if name == "roughness":
            return "alpha", conv
    elif name in ("roughness_x", "roughness_y"):
        return "alpha_" + name[-1], conv
    return None


def _summarise(post_like, model, layout):
    summary = {}
    order = list(layout.names)
    if "alpha" in order:
        order[order.index("alpha") + 1 : order.index("alpha") + 1] = [
            "alpha_x", "alpha_y", "roughness"]
    for axis in ("x", "y"):
        if f"alpha_{axis}" in layout.names:
            order.append(f"roughness_{axis}")
    for name in order:
        summary[name] = _stats(post_like.samples(name))
    return summary


# ---------------------------------------------------------------------- the API
def sample_posterior(
    table,
    model,
    fit_result=None,
    *,
    walkers=32,
    steps=5000,
    seed=0,
    progress=True,
    chain_path=None,
    prior=None,
    likelihood=None,
    sigma=None,
    df=4.0,
    fix=None,
    loss=None,
    log_floor=None,
    dtype="float64",
    tau_factor=50.0,
    check_every=100,
    save_every=10.0,
    init_scale=1.0,
):
    """Sample the posterior of ``model``'s free parameters given ``table`` with emcee.

    Parameters
    ----------
    table : MeasurementTable
    model : Model
    fit_result : FitResult, optional
        The least-squares fit to start from (its loss and fixed parameters are used);
        default: :func:`microfit.fit` is run first (with ``loss`` and ``fix``).
    walkers : int
        Ensemble size (at least twice the number of sampled entries).
    steps : int
        Step cap: the total chain length, a chain resumed from ``chain_path`` included. The
        run stops earlier once the chain is longer than ``tau_factor`` autocorrelation times.
    seed : int
        Seeds the initial positions and emcee's random state (a resumed chain continues
        with its saved random state).
    progress : bool or str
        emcee's (tqdm) progress bar; ``"notebook"`` for Jupyter.
    chain_path : str or Path, optional
        ``.npz`` file the chain is saved to (atomically, every ``save_every`` seconds, at the
        end and on interruption) and resumed from when it exists.
    prior : dict, optional
        Per free parameter (and ``"sigma"`` for the nuisance scale): ``"uniform"`` (default:
        uniform within the bounds), ``"log-uniform"`` (density ``1/p``, e.g. for ``alpha``;
        the default of ``"sigma"``), ``("uniform", lower, upper)``,
        ``("log-uniform", lower, upper)`` or ``("normal", mean, sd)`` (truncated to the
        bounds; e.g. ``{"f0": ("normal", 0.04, 0.01)}``). Colour values: scalars or one per
        channel.
    likelihood : {"gaussian", "student-t"}, optional
        Noise model of the residuals; default Gaussian, Student-t for the ``"robust"`` loss.
    sigma : None, "table", "nuisance" or float
        Residual scale: the table's sigma (the default when it has one), a nuisance parameter
        sampled with the others (the default otherwise), or a known value in residual units
        (e.g. the log-space sigma of the ``"log"`` loss). The loss's residual already divides
        by the table's sigma when the table has one; a nuisance or known scale then multiplies
        it (a sigma-inflation factor).
    df : float
        Degrees of freedom of the Student-t likelihood.
    fix : dict, optional
        Fixed parameters (only without ``fit_result``; with it, the fit's are used).
    loss : str, optional
        The residual (:mod:`microfit.fitting.losses`); default the fit's, or ``"log"``.
    log_floor : float or array, optional
        ``eps`` of the log residual, as in :func:`microfit.fit`.
    dtype : {"float64", "float32"}
        Precision of the log-probability's BRDF evaluation.
    tau_factor : float
        Convergence: chain length > ``tau_factor`` times the largest autocorrelation time.
    check_every : int
        Steps between convergence checks (and possible saves).
    save_every : float
        Minimum seconds between periodic saves of the chain.
    init_scale : float
        Walkers start at ``N(p_lsq, init_scale^2 C_laplace)`` restricted to the bounds.

    Returns
    -------
    Posterior

    Warns
    -----
    ConvergenceWarning
        When the chain is not longer than ``tau_factor`` autocorrelation times at the step
        cap, or when the acceptance fraction is suspicious.

    Raises
    ------
    ValueError
        Bad arguments, a ``fit_result`` of another table, or a ``chain_path`` holding the
        chain of a different problem.

    References
    ----------
    Goodman & Weare 2010 (the stretch move); Foreman-Mackey et al. 2013 (emcee); Sokal 1997
    (autocorrelation time).

    Examples
    --------
    >>> post = sample_posterior(table, model, fit_result, steps=2000, progress=False)  # doctest: +SKIP
    >>> post.summary["alpha"]["median"], post.interval("alpha", 0.9)  # doctest: +SKIP
    """
    import emcee

    t_start = time.perf_counter()
    if not isinstance(table, MeasurementTable):
        raise TypeError(f"table must be a MeasurementTable, got {type(table).__name__}")
    if not isinstance(model, Model):
        raise TypeError(f"model must be a microfit.Model, got {type(model).__name__}")
    if dtype not in ("float64", "float32"):
        raise ValueError(f"unknown dtype {dtype!r}; valid: 'float64', 'float32'")
    for name, value, minimum in (("walkers", walkers, 2), ("steps", steps, 1),
                                 ("check_every", check_every, 1)):
        if isinstance(value, bool) or int(value) != value or value < minimum:
            raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    walkers, steps, check_every = int(walkers), int(steps), int(check_every)

    if fit_result is None:
        loss = "log" if loss is None else loss
        fit_result = _lsq.fit(table, model, loss=loss, fix=fix, seed=seed)
    else:
        if fit_result.model != model:
            raise ValueError(f"fit_result is a fit of {fit_result.model!r}, not of {model!r}")
        n_fit = fit_result.data.get("n_samples")
        sha = fit_result.data.get("sha256")
        if n_fit is not None and n_fit != table.n_samples or (
            sha is not None and table.sha256 is not None and sha != table.sha256
        ):
            raise ValueError("fit_result is a fit of another table "
                             f"({n_fit} samples, sha256 {sha}); fit this one first")
        fit_loss = fit_result.diagnostics.get("loss", "log")
        if loss is not None and loss != fit_loss:
            raise ValueError(f"loss={loss!r} but fit_result was fitted with loss={fit_loss!r}")
        loss = fit_loss
        fit_fixed = {n: fit_result.params[n] for n in fit_result.fixed}
        if fix is not None and set(fix) != set(fit_fixed):
            raise ValueError(f"fix={sorted(fix)} but fit_result fixed {sorted(fit_fixed)}")
        fix = fit_fixed
    if loss not in _lsq.LOSSES:
        raise ValueError(f"unknown loss {loss!r}; valid: {', '.join(map(repr, _lsq.LOSSES))}")
    fixed = _lsq._as_fixed(model, fix, table.n_channels)

    problem = _problem(table, model, fit_result, loss, fixed, prior, likelihood, sigma, df,
                       log_floor, dtype)
    if walkers < 2 * problem.ndim:
        raise ValueError(f"walkers={walkers} is fewer than twice the {problem.ndim} sampled "
                         f"entries ({', '.join(problem.labels)}); use at least "
                         f"{2 * problem.ndim}")
    compile_before = COMPILE_STATS["seconds"]
    log_prob = _batched(problem, (walkers + 1) // 2)
    fingerprint = _fingerprint(problem, table, walkers, dtype)

    rng = np.random.default_rng(seed)
    run = _run_ensemble(
        log_prob,
        lambda: _initial_positions(problem, fit_result, walkers, rng, log_prob, init_scale),
        labels=problem.labels, walkers=walkers, steps=steps, seed=seed, progress=progress,
        chain_path=chain_path, fingerprint=fingerprint, tau_factor=tau_factor,
        check_every=check_every, save_every=save_every,
    )
    flat, burn, thin, warn = _reduce(run, problem.labels, tau_factor, chain_path)
    for message in warn:
        warnings.warn(message, ConvergenceWarning, stacklevel=2)
    n, tau, converged, acc = run["n"], run["tau"], run["converged"], run["acceptance"]
    tau_max = float(np.max(tau)) if np.all(np.isfinite(tau)) else float("nan")
    diagnostics = {
        "sampler": f"emcee {emcee.__version__} EnsembleSampler (stretch move, vectorize=True)",
        "walkers": walkers,
        "n_steps": int(n),
        "n_steps_resumed": int(run["resumed"]),
        "step_cap": steps,
        "converged": bool(converged),
        "tau": {label: float(t) for label, t in zip(problem.labels, tau)},
        "tau_max": tau_max,
        "tau_factor": float(tau_factor),
        "burn_in": int(burn),
        "thin": int(thin),
        "n_samples": int(len(flat)),
        "acceptance_fraction": float(np.mean(acc)),
        "acceptance_min": float(np.min(acc)),
        "acceptance_max": float(np.max(acc)),
        "warnings": warn,
        "likelihood": problem.likelihood,
        "df": problem.df if problem.likelihood == "student-t" else None,
        "loss": problem.loss,
        "sigma": problem.sigma_mode,
        "sigma_known": problem.s_known if problem.sigma_mode == "known" else None,
        "priors": problem.prior_doc,
        "parameter_space": "constrained values, hard bounds"
        + ("; rotation in a window of width pi centred on the fit"
           if "rotation" in problem.layout.names else "")
        + ("; alpha_x >= alpha_y" if problem.ordered is not None else ""),
        "dtype": dtype,
        "seed": int(seed),
        "chain_path": None if chain_path is None else str(chain_path),
        "log_prob_calls": int(log_prob.calls),
        "log_prob_s": float(log_prob.seconds),
        "compile_time_s": float(COMPILE_STATS["seconds"] - compile_before),
    }
    post = Posterior(
        summary={}, diagnostics=diagnostics, chain=flat, labels=problem.labels,
        full_chain=run["chain"], log_probs=run["log_prob"], tau=np.asarray(tau), burn_in=burn,
        thin=thin, fit_result=fit_result, model=model, fixed=fixed, layout=problem.layout,
        log_prob=log_prob,
    )
    post.summary = _summarise(post, model, problem.layout)
    if problem.nuisance:
        diagnostics["nuisance"] = {NUISANCE: _stats(post.samples(NUISANCE))}
    diagnostics["wall_time_s"] = time.perf_counter() - t_start
    return post
