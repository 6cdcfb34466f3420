"""The log residual below the log floor (:mod:`microfit.solve.logloss`).

``log(f + eps) - log(y + eps)`` as a difference of two logs keeps none of ``f - y`` for a row
far below the floor, and a known sigma scales that residual by about ``eps / sigma``: on a
Beckmann table whose tail falls to 1e-140 the log-loss fit with sigma stopped hundreds of
standard errors from the truth. These tests hold the residual to a long-double reference
(exact decimal arithmetic) and the fit to the truth.
"""

from __future__ import annotations

import decimal
import warnings

import jax
import jax.numpy as jnp
import numpy as np

import microfit
from microfit.frames import uniform_hemisphere
from microfit.solve.logloss import log_residual


def _reference(f, y, eps):
    """``log(f + eps) - log(y + eps)`` in 340-digit decimal arithmetic (the float inputs are
    exact there; the smallest residual of the grid, ~1e-300, against logs of ~10, needs ~310)."""
    ctx = decimal.Context(prec=340)
    out = []
    for a, b, e in zip(f, y, eps):
        a, b, e = decimal.Decimal(a), decimal.Decimal(b), decimal.Decimal(e)
        out.append(float(ctx.subtract(ctx.ln(ctx.add(a, e)), ctx.ln(ctx.add(b, e)))))
    return np.array(out)


def _cases():
    """Data from 1e-290 to 1e2 against floors 1e-12 to 1e-2, with model values from 0 to 11 y
    (both branches, the switch at ``x = -1/2`` and differences down to 1e-12 relative; every
    intermediate a normal number, since XLA:CPU flushes subnormals to zero)."""
    y = 10.0 ** np.arange(-290.0, 3.0, 7.0)
    rel = np.array([-1.0, -0.9, -0.5000001, -0.4999999, -0.3, -1e-3, -1e-12, 1e-12, 1e-6,
                    0.01, 0.5, 10.0])
    eps = np.array([1e-12, 1e-6, 1e-2])
    yy, rr, ee = np.meshgrid(y, rel, eps, indexing="ij")
    return (yy * (1.0 + rr)).ravel(), yy.ravel(), ee.ravel()


def _bound(f, y, eps, ref):
    """The module's accuracy claim, 1e-15 of ``max(|r|, (y + eps) / (f + eps))`` (a few ulps,
    and a few ulps of the ratio where the model is far below the data)."""
    return 1e-15 * np.maximum(np.abs(ref), (y + eps) / (f + eps))


def test_log_residual_equals_the_exact_value():
    """Within the module's bound everywhere, numpy and jax alike, and within 1e-15 of the
    residual itself wherever the model is within a factor 2 of the data (measured: 3.2e-16);
    the difference of two logs misses by more than 100 % below the floor, as the grid shows."""
    f, y, eps = _cases()
    ref = _reference(f, y, eps)
    close = (f + eps) > 0.5 * (y + eps)
    with jax.enable_x64(True):
        got_jax = np.asarray(log_residual(jnp.asarray(f), jnp.asarray(y), jnp.asarray(eps)))
    for got in (log_residual(f, y, eps, xp=np), got_jax):
        err = np.abs(got - ref)
        assert np.all(err <= _bound(f, y, eps, ref)), float(np.max(err / _bound(f, y, eps, ref)))
        assert np.all(err[close] <= 1e-15 * np.abs(ref[close]))
    naive = np.log(f + eps) - np.log(y + eps)
    below = (ref != 0) & (y < 1e-3 * eps)
    assert np.max(np.abs(naive[below] - ref[below]) / np.abs(ref[below])) > 0.5


def test_log_residual_derivative_is_one_over_f_plus_eps():
    """``d r / d f = 1 / (f + eps)``, within the same bound relative to it."""
    f, y, eps = _cases()
    with jax.enable_x64(True):
        grad = np.asarray(jax.vmap(jax.grad(log_residual))(
            jnp.asarray(f), jnp.asarray(y), jnp.asarray(eps)))
    want = 1.0 / (f + eps)
    assert np.all(np.abs(grad - want) / want <= 1e-15 * np.maximum(1.0, (y + eps) / (f + eps)))


def test_log_loss_with_sigma_recovers_a_table_below_its_floor():
    """A noise-free Beckmann table whose tail falls far below the floor (1e-100 and less),
    sigma 5 % of each value: the log-loss fit converges on the truth within the convergence
    rule's 0.01 standard errors, as the sigma loss does (with the residual a difference of
    logs it stopped, unconverged, about 700 standard errors away in alpha)."""
    rng = np.random.default_rng(2)
    wi = uniform_hemisphere(200, rng, min_elevation_deg=10.0)
    wo = uniform_hemisphere(200, rng, min_elevation_deg=10.0)
    model = microfit.Model(ndf="beckmann")
    truth = dict(alpha=0.2, f0=[0.6, 0.6, 0.6])
    with jax.enable_x64(True):
        f = np.asarray(model.eval(model.params(**truth), wi, wo))
    assert f.min() < 1e-100 and f.max() > 1.0
    table = microfit.MeasurementTable.from_arrays(wi, wo, f, sigma=0.05 * f)
    for loss in ("log", "sigma"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a noise-free table's lack-of-fit notes
            result = microfit.fit(table, model, loss=loss)
        assert result.converged, (loss, result.diagnostics.message)
        for name, value in truth.items():
            err = np.abs(np.asarray(result.params[name]) - value)
            assert np.all(err <= 0.01 * np.asarray(result.stderr[name])), (loss, name, err)
