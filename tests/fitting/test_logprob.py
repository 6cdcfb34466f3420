"""The compiled log-probability of the posterior (microfit.fitting._logprob): its reduction
structure. Its values are tested against the fit's objective in test_posterior.py."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from microfit.fitting import _logprob
from posterior_cases import MODEL, copper  # noqa: F401 (a fixture)


def test_log_likelihood_is_reduced_as_per_channel_1d_sums(copper):  # noqa: F811
    table, _, result = copper
    target = _logprob.build_target(table, MODEL, result, "log", {}, None, None, None, 4.0,
                                   None, "float64")
    lp = _logprob.batched(target, 2)
    t = jnp.asarray([0.12, 0.9, 0.6, 0.5])
    jaxpr = jax.make_jaxpr(partial(_logprob.log_prob_one, **target.static()))(t, *lp.dynamic)
    sums = [e for e in _equations(jaxpr.jaxpr) if e.primitive.name == "reduce_sum"]
    big = [e for e in sums if e.invars[0].aval.size >= table.n_samples]
    assert len(big) == table.n_channels  # one sum per channel ...
    assert all(e.invars[0].aval.shape == (table.n_samples,) for e in big)  # ... each 1-D


def _equations(jaxpr):
    """Every equation of a jaxpr, nested ones (pjit, custom_jvp, ...) included."""
    for eqn in jaxpr.eqns:
        yield eqn
        for sub in _sub_jaxprs(eqn.params):
            yield from _equations(sub)


def _sub_jaxprs(params):
    for value in params.values():
        for v in value if isinstance(value, (tuple, list)) else (value,):
            inner = getattr(v, "jaxpr", None)
            if inner is not None and hasattr(inner, "eqns"):
                yield inner
            elif hasattr(v, "eqns"):
                yield v
