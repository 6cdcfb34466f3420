"""Priors of the posterior: the support (bounds) and density of every sampled entry.

The sampler works on the constrained parameters with hard bounds (see
:mod:`microfit.fitting.posterior`), so a prior is a support ``[lower, upper]`` per entry and a
density on it: uniform, log-uniform (``1/p``; Jeffreys 1961 for a scale) or a normal truncated
to the support. :func:`parse_prior` turns the user's ``prior`` dict into that description
(:class:`Prior`), raising a :class:`ValueError` that names the parameter for every bad spec.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..params import SPECS

__all__ = ["PRIORS", "NUISANCE", "NUISANCE_BOUNDS", "LOG_LOWER", "Prior", "entry_bounds",
           "parse_prior"]

PRIORS = ("uniform", "log-uniform", "normal")

#: Name and bounds of the nuisance residual scale.
NUISANCE = "sigma"
NUISANCE_BOUNDS = (1e-6, 1e3)

#: Parameters whose bound transform is logarithmic: their log-uniform prior's lower bound is
#: that of the transform (``k`` may be 0 otherwise).
LOG_LOWER = 1e-4


class Prior(NamedTuple):
    """The prior of every sampled entry (arrays of the entry count)."""

    lower: np.ndarray
    """Lower end of the support."""
    upper: np.ndarray
    """Upper end of the support."""
    log_uniform: np.ndarray
    """Density ``1/p`` on the support (bool)."""
    normal: np.ndarray
    """Normal density (bool), mean :attr:`mean`, standard deviation :attr:`sd`."""
    mean: np.ndarray
    sd: np.ndarray
    doc: dict
    """JSON-able description per parameter (the diagnostics' ``priors``)."""


def entry_bounds(name):
    """The bounds ``(lower, upper)`` of parameter ``name`` (:data:`microfit.params.SPECS`)."""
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


def _kind_and_numbers(name, spec):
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
    return kind, numbers


def parse_prior(prior, names, sizes, entry_lo, entry_hi):
    """The :class:`Prior` of the sampled entries; raises for bad specs.

    Parameters
    ----------
    prior : dict or None
        ``{name: spec}``: ``"uniform"`` (the default), ``"log-uniform"`` (the default of the
        nuisance ``"sigma"``), ``("uniform", lower, upper)``, ``("log-uniform", lower,
        upper)`` or ``("normal", mean, sd)``; colour values are scalars or one per channel.
    names, sizes : sequence
        The sampled parameters and their entry counts, in order.
    entry_lo, entry_hi : ndarray
        The parameters' own bounds per entry; a prior's range must lie inside them.
    """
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
        kind, numbers = _kind_and_numbers(
            name, prior.get(name, "log-uniform" if name == NUISANCE else "uniform"))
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
                lo[sl] = np.maximum(lo[sl], LOG_LOWER if name != NUISANCE else lo[sl])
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
    return Prior(lo, hi, log_uniform, normal, mu, sd, doc)
