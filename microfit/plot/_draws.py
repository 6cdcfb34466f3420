"""The fitted BRDF evaluated for figures, and its uncertainty band over parameter draws
(posterior draws, or the Laplace approximation of the fit without one)."""

from __future__ import annotations

import numpy as np

from ..params import parse_label


def evaluate(model, params, wi, wo):
    import jax
    import jax.numpy as jnp

    with jax.enable_x64(True):
        p = {k: jnp.asarray(np.asarray(v, dtype=np.float64)) for k, v in params.items()}
        out = model.eval(p, jnp.asarray(wi, jnp.float64), jnp.asarray(wo, jnp.float64))
        return np.asarray(out, dtype=np.float64)


def model_params(result):
    names = result.model.param_names + result.model.optional_param_names
    return {k: np.asarray(v, dtype=np.float64) for k, v in result.params.items() if k in names}


def laplace_draws(result, n, seed):
    """Parameter dicts drawn from the Laplace approximation of the fit (clipped to bounds)."""
    from ..params import SPECS

    base = model_params(result)
    labels = list(result.covariance_names)
    cov = np.nan_to_num(np.asarray(result.covariance, dtype=np.float64))
    if not labels or cov.shape != (len(labels), len(labels)):
        return [base]
    mean = []
    for label in labels:
        entry = parse_label(label)
        value = np.atleast_1d(base[entry.name])
        mean.append(value[entry.index] if entry.index is not None else float(value[0]))
    rng = np.random.default_rng(seed)
    draws = rng.multivariate_normal(np.array(mean), cov, size=n, method="eigh")
    out = []
    for row in draws:
        params = {k: np.array(v, dtype=np.float64) for k, v in base.items()}
        for label, value in zip(labels, row):
            name, index = parse_label(label)
            spec = SPECS[name]
            if name != "rotation":
                value = min(max(value, max(spec.lower, 1e-6)), spec.upper)
            if index is not None:
                params[name][index] = value
            else:
                params[name] = np.array(value)
        out.append(params)
    return out


def credible_band(model, draws, wi, wo, level):
    """Equal-tailed ``level`` band of the BRDF over parameter draws: ``(lower, upper)``."""
    values = np.stack([evaluate(model, p, wi, wo) for p in draws])
    tail = 0.5 * (1.0 - level)
    return np.quantile(values, tail, axis=0), np.quantile(values, 1.0 - tail, axis=0)


def parameter_draws(result, posterior, n_draws, seed):
    if posterior is not None:
        return posterior.param_draws(n_draws, seed=seed), "posterior"
    return laplace_draws(result, n_draws, seed), "Laplace"
