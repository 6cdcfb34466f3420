"""The log-posterior of the sampler: one jitted, vmapped program per configuration.

:func:`build_target` gathers everything static about one posterior (:class:`Target`: sampled
entries, support, priors, likelihood, the prepared data); :func:`batched` compiles the
log-probability for it and wraps it as emcee's vectorised ``log_prob_fn``
(:class:`BatchedLogProb`). The per-channel residuals come from the least-squares residual
(so the likelihood matches the fit's loss exactly) and are reduced per channel as 1-D sums
(XLA:CPU reduces three 1-D arrays much faster than one ``(N, 3)`` array).

Likelihoods (residual ``r``, scale ``s``; Jeffreys' ``1/s`` prior for a nuisance scale):
``"gaussian"`` ``-sum(r^2) / (2 s^2) - n log s``; ``"student-t"`` (``df = nu``)
``-(nu + 1)/2 sum(log(1 + r^2/(nu s^2))) - n log s``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..cache import ProgramTable, compiled
from ..params import SPECS, to_unconstrained
from ._layout import Layout
from ._prior import NUISANCE, NUISANCE_BOUNDS, entry_bounds, parse_prior
from ._problem import prepare
from ._residual import residual

__all__ = ["LIKELIHOODS", "COMPILE_STATS", "Target", "LogProbArgs", "BatchedLogProb",
           "build_target", "batched", "compile_log_prob", "log_prob_one"]

LIKELIHOODS = ("gaussian", "student-t")

#: Compilations of the log-probability (count and seconds; ``loaded`` from the persistent
#: cache), for tests and diagnostics.
COMPILE_STATS = {"count": 0, "seconds": 0.0, "loaded": 0, "load_seconds": 0.0}
_COMPILED = ProgramTable()


class LogProbArgs(NamedTuple):
    """The dynamic (array) arguments of the log-probability program."""

    data: object
    """The prepared table (:class:`~._problem.Problem`, residual normalisation 1)."""
    lower: object
    upper: object
    log_uniform: object
    normal: object
    mean: object
    inv_sd: object
    df: object
    """Degrees of freedom of the Student-t likelihood."""
    scale: object
    """The known residual scale (1 for the table's sigma)."""
    n_res: object
    """Number of residuals (weighted rows times channels)."""


@dataclass
class Target:
    """Everything static about one posterior: entries, support, priors, likelihood, data."""

    model: object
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
    data: object = field(repr=False, default=None)

    @property
    def ndim(self):
        return len(self.labels)

    def inside(self, theta):
        """Which rows of ``theta`` lie inside the prior's support (numpy, float64)."""
        ok = np.all((theta >= self.lo) & (theta <= self.hi), axis=-1)
        if self.ordered is not None:
            ok &= theta[..., self.ordered[0]] >= theta[..., self.ordered[1]]
        return ok

    def static(self):
        """The static arguments of :func:`log_prob_one`."""
        return dict(model=self.model, layout=self.layout, loss=self.loss,
                    likelihood=self.likelihood, nuisance=self.nuisance, ordered=self.ordered)

    def dynamic(self):
        """The :class:`LogProbArgs` of this target as device arrays of its dtype."""
        to = partial(jnp.asarray, dtype=self.dtype)
        return LogProbArgs(
            data=self.data, lower=to(self.lo), upper=to(self.hi),
            log_uniform=jnp.asarray(self.log_uniform), normal=jnp.asarray(self.normal),
            mean=to(self.mu), inv_sd=to(1.0 / self.sd), df=to(self.df),
            scale=to(self.s_known), n_res=to(float(self.n_res)))


# ---------------------------------------------------------------------- the jitted core
def _to_z(layout, theta):
    """Constrained entries -> the unconstrained vector of :class:`Layout` (scalar work)."""
    parts = [jnp.atleast_1d(to_unconstrained(name, value))
             for name, value in layout.split(theta).items()]
    return jnp.concatenate(parts)


def log_prob_one(t, args, *, model, layout, loss, likelihood, nuisance, ordered):
    """Log-posterior of one position ``t`` (constrained entries, then the nuisance scale).

    ``args`` is a :class:`LogProbArgs`. Outside the support, or where the value is not
    finite, ``-inf`` (never NaN, which emcee rejects).
    """
    k = layout.size
    inside = jnp.all((t >= args.lower) & (t <= args.upper))
    if ordered is not None:
        inside = inside & (t[ordered[0]] >= t[ordered[1]])
    tc = jnp.clip(t, args.lower, args.upper)  # keeps the BRDF finite; t is rejected anyway
    res = residual(model, layout, loss, _to_z(layout, tc[:k]), args.data)
    s = tc[k] if nuisance else args.scale
    # Per-channel 1-D sums; the scalar factors are per walker, never per sample.
    if likelihood == "gaussian":
        loglike = -0.5 / (s * s) * sum(jnp.sum(r * r) for r in res)
    else:
        c = 1.0 / (args.df * s * s)
        loglike = -0.5 * (args.df + 1.0) * sum(jnp.sum(jnp.log1p(c * (r * r))) for r in res)
    loglike = loglike - args.n_res * jnp.log(s)
    lu, nm = args.log_uniform, args.normal
    logprior = -jnp.sum(jnp.where(lu, jnp.log(jnp.where(lu, tc, 1.0)), 0.0))
    logprior = logprior - 0.5 * jnp.sum(jnp.where(nm, ((tc - args.mean) * args.inv_sd) ** 2, 0.0))
    out = loglike + logprior
    return jnp.where(inside & jnp.isfinite(out), out, -jnp.inf)


_STATIC = ("model", "layout", "loss", "likelihood", "nuisance", "ordered")


@partial(jax.jit, static_argnames=_STATIC)
def _log_prob(theta, args, **static):
    """:func:`log_prob_one` of every row of ``theta`` (``(B, P)``), in one vmapped call."""
    return jax.vmap(lambda t: log_prob_one(t, args, **static))(theta)


def compile_log_prob(jitted, static, *dynamic):
    """The AOT executable of ``jitted`` for these static values and argument shapes.

    Returning the executable (rather than calling through a cache on every call, as
    :func:`microfit.cache.call` does) keeps the per-call cost of emcee's many small
    calls at the executable's own dispatch.
    """
    return compiled(jitted, static, *dynamic, cache=_COMPILED, stats=COMPILE_STATS)


class BatchedLogProb:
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


def batched(target, batch):
    """Compile (or fetch) the log-probability of ``target`` and wrap it for emcee."""
    with jax.enable_x64(True):
        dynamic = (target.dynamic(),)
        example = jnp.zeros((batch, target.ndim), target.dtype)
        executable = compile_log_prob(_log_prob, target.static(), example, *dynamic)
    return BatchedLogProb(executable, dynamic, batch, target.dtype)


# ---------------------------------------------------------------------- the target
def _sigma_mode(sigma, table):
    """``(mode, known scale)`` of the ``sigma`` argument."""
    if sigma is None:
        return ("table" if table.sigma is not None else "nuisance"), 1.0
    if isinstance(sigma, str):
        if sigma not in ("table", "nuisance"):
            raise ValueError(f"sigma must be None, 'table', 'nuisance' or a positive number, "
                             f"got {sigma!r}")
        if sigma == "table" and table.sigma is None:
            raise ValueError("sigma='table' but the table has no sigma column; use "
                             "sigma='nuisance' or a known value")
        return sigma, 1.0
    s_known = float(sigma)
    if not (math.isfinite(s_known) and s_known > 0):
        raise ValueError(f"sigma must be positive, got {sigma!r}")
    return "known", s_known


def build_target(table, model, fit_result, loss, fixed, prior, likelihood, sigma, df,
                 log_floor, dtype):
    """The :class:`Target` of ``model``'s free parameters given ``table``; raises
    :class:`ValueError` for bad arguments.

    The rotation of an anisotropic model is sampled in the window of width pi centred on
    ``fit_result``'s value, and ``alpha_x >= alpha_y`` when both and the rotation are free
    (one copy of the label-switching posterior).
    """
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
    sigma_mode, s_known = _sigma_mode(sigma, table)
    nuisance = sigma_mode == "nuisance"

    entry_lo, entry_hi = [], []
    for name, size in zip(layout.names, sizes):
        a, b = entry_bounds(name)
        if name == "rotation":
            r = float(fit_result.params["rotation"])
            a, b = r - 0.5 * math.pi, r + 0.5 * math.pi
        entry_lo += [a] * size
        entry_hi += [b] * size
    names, psizes, labels = list(layout.names), list(sizes), list(layout.labels)
    if nuisance:
        entry_lo.append(NUISANCE_BOUNDS[0])
        entry_hi.append(NUISANCE_BOUNDS[1])
        names.append(NUISANCE)
        psizes.append(1)
        labels.append(NUISANCE)
    pr = parse_prior(prior, names, psizes, np.array(entry_lo, float), np.array(entry_hi, float))
    ordered = None
    if {"alpha_x", "alpha_y", "rotation"} <= set(layout.names):
        ordered = (labels.index("alpha_x"), labels.index("alpha_y"))

    jdtype = jnp.float64 if dtype == "float64" else jnp.float32
    with jax.enable_x64(True):
        # Residual normalisation 1: a log-likelihood, not the fit's mean square.
        data = prepare(table, residual_loss, fixed, log_floor, None, jdtype)._replace(
            norm=jnp.asarray(1.0, jdtype))
    weight_rows = table.n_samples if table.weight is None else int(np.sum(table.weight > 0))
    return Target(
        model=model, layout=layout, loss=residual_loss, likelihood=likelihood,
        sigma_mode=sigma_mode, nuisance=nuisance, df=float(df), s_known=s_known,
        labels=tuple(labels), lo=pr.lower, hi=pr.upper, log_uniform=pr.log_uniform,
        normal=pr.normal, mu=pr.mean, sd=pr.sd, ordered=ordered, fixed=fixed,
        n_res=weight_rows * table.n_channels, prior_doc=pr.doc, dtype=jdtype, data=data,
    )
