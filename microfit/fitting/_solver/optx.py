"""optimistix's least-squares solvers for a fit (imported only when one is chosen).

References
----------
P. Kidger, optimistix, ``optx.least_squares``; J. J. More, "The Levenberg-Marquardt
algorithm: implementation and theory" (1978) for the trust-region constants.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from .._residual import residual_with_jacobian

__all__ = ["TRUST_REGION", "make_solver", "capped", "solve", "message"]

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


class _Capped(eqx.Module):
    """``inner`` with its step cap as data: the step count rides in the solver's state and
    :meth:`terminate` stops the loop at ``cap``, so one program serves every cap.

    optimistix's own ``max_steps`` must be a Python int (``equinox.internal.while_loop``
    checks ``type(max_steps) is int``): every cap compiled a program of its own. Stopping in
    ``terminate`` once ``count >= cap`` with ``nonlinear_max_steps_reached`` is the loop
    ``~terminate & successful & (step < max_steps)`` of ``optimistix._iterate._iterate``
    step for step: the same iterates, step count and result code.
    """

    inner: object
    cap: object

    @property
    def rtol(self):
        return self.inner.rtol

    @property
    def atol(self):
        return self.inner.atol

    @property
    def norm(self):
        return self.inner.norm

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        state = self.inner.init(fn, y, args, options, f_struct, aux_struct, tags)
        return state, jnp.zeros((), jnp.int32)

    def step(self, fn, y, args, options, state, tags):
        inner_state, count = state
        y, inner_state, aux = self.inner.step(fn, y, args, options, inner_state, tags)
        return y, (inner_state, count + 1), aux

    def terminate(self, fn, y, args, options, state, tags):
        """``inner``'s ``(terminate, result)``, also stopping once ``cap`` steps were taken,
        with optimistix's verdict for a spent budget (``nonlinear_max_steps_reached``)."""
        inner_state, count = state
        done, result = self.inner.terminate(fn, y, args, options, inner_state, tags)
        spent = (count >= self.cap) & jnp.invert(done)
        result = optx.RESULTS.where(spent & (result == optx.RESULTS.successful),
                                    optx.RESULTS.nonlinear_max_steps_reached, result)
        return done | spent, result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return self.inner.postprocess(fn, y, aux, args, options, state[0], tags, result)


class _CappedLeastSquares(_Capped, optx.AbstractLeastSquaresSolver):
    """:class:`_Capped` of a least-squares solver (Gauss-Newton, LM, dogleg)."""


class _CappedMinimiser(_Capped, optx.AbstractMinimiser):
    """:class:`_Capped` of a minimiser (BFGS: ``optx.least_squares`` minimises ``r^T r / 2``)."""


def capped(inner, cap):
    """``inner`` stopping after ``cap`` steps (an int or a traced integer array)."""
    cls = _CappedMinimiser if isinstance(inner, optx.AbstractMinimiser) else _CappedLeastSquares
    return cls(inner=inner, cap=jnp.asarray(cap, jnp.int32))


def solve(rtol, atol, z0, problem, *, model, layout, loss, solver, max_steps):
    """``(z, result code, steps)`` of optimistix's ``solver`` from ``z0`` (traced), at most
    ``max_steps`` steps: a Python int or a traced integer (data: one program for every cap)."""
    fn = residual_with_jacobian(model, layout, loss, problem)
    inner = make_solver(solver, rtol, atol, z0.dtype)
    sol = optx.least_squares(fn, capped(inner, max_steps), z0, args=None, max_steps=None,
                             throw=False)
    return sol.value, sol.result._value, sol.stats["num_steps"]


def message(code):
    """optimistix's message of a result code ('' for success)."""
    return optx.RESULTS._index_to_message[code]
