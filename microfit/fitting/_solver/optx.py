"""optimistix's least-squares solvers for a fit (imported only when one is chosen).

References
----------
P. Kidger, optimistix, ``optx.least_squares``; J. J. More, "The Levenberg-Marquardt
algorithm: implementation and theory" (1978) for the trust-region constants.
"""

from __future__ import annotations

import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from .._residual import residual_with_jacobian

__all__ = ["TRUST_REGION", "make_solver", "solve", "message"]

#: optimistix's defaults grow the trust radius only when the actual reduction is 99 % of the
#: predicted one, so a fit from a grid start crawled for tens of steps with the damping
#: stuck near its initial value; More (1978) uses 0.75/0.25.
TRUST_REGION = dict(high_cutoff=0.75, low_cutoff=0.25, high_constant=3.5, low_constant=0.25)


class _LevenbergMarquardt(optx.AbstractGaussNewton):
    """optimistix's Levenberg-Marquardt (damped Newton descent in a classical trust region),
    with the trust-region constants :data:`TRUST_REGION`."""

    rtol: float
    atol: float
    norm: object
    descent: optx.DampedNewtonDescent
    search: optx.ClassicalTrustRegion
    verbose: object

    def __init__(self, rtol, atol, linear_solver):
        self.rtol = rtol
        self.atol = atol
        self.norm = optx.max_norm
        self.descent = optx.DampedNewtonDescent(linear_solver=linear_solver)
        self.search = optx.ClassicalTrustRegion(**TRUST_REGION)
        self.verbose = lambda **kwargs: None


def make_solver(name, rtol, atol, dtype):
    """The optimistix solver called ``name`` (one of ``SOLVERS`` but ``"lm"``)."""
    if name == "optimistix-lm":
        # Normal equations (Cholesky of J^T J + lambda I) in float64: P is small and the
        # system well conditioned; QR in float32, where squaring the condition number hurts.
        linear = lx.Normal(lx.Cholesky()) if dtype == jnp.float64 else lx.QR()
        return _LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=linear)
    if name == "gauss-newton":
        linear = lx.Normal(lx.Cholesky()) if dtype == jnp.float64 else lx.QR()
        return optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=linear)
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    raise ValueError(f"unknown optimistix solver {name!r}")


def solve(rtol, atol, z0, problem, *, model, layout, loss, solver, max_steps):
    """``(z, result code, steps)`` of optimistix's ``solver`` from ``z0`` (traced)."""
    fn = residual_with_jacobian(model, layout, loss, problem)
    sol = optx.least_squares(fn, make_solver(solver, rtol, atol, z0.dtype), z0, args=None,
                             max_steps=max_steps, throw=False)
    return sol.value, sol.result._value, sol.stats["num_steps"]


def message(code):
    """optimistix's message of a result code ('' for success)."""
    return optx.RESULTS._index_to_message[code]
