"""Standard errors of exported values: the delta method through a conversion.

A fit carries the covariance ``C`` of its free parameters (``FitResult.covariance``, in the
order of ``covariance_names``, constrained units). An exporter turns the parameters into a
target's values with a differentiable function ``g``; to first order the exported values
have covariance ``J C J^T`` with ``J = dg/dtheta`` at the fit (the delta method, e.g.
G. Casella, R. L. Berger, *Statistical Inference*, 2nd ed., sec. 5.5.4). ``J`` is computed
with ``jax.jacfwd``, so no conversion has its derivative written by hand.
"""

from __future__ import annotations

import re
from typing import NamedTuple

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

__all__ = ["FitVector", "fit_vector", "Propagated", "propagate"]

_LABEL = re.compile(r"^(?P<name>[a-z_0-9]+)(?:\[(?P<index>\d+)\])?$")


class FitVector(NamedTuple):
    """The free parameters of a fit as one vector, and how to rebuild the parameter dict.

    Attributes
    ----------
    labels : tuple of str
        ``covariance_names`` of the fit (``"alpha"``, ``"f0[0]"``, ...).
    theta : ndarray (P,)
        Their fitted values.
    covariance : ndarray (P, P)
    base : dict of name -> ndarray
        Every parameter of the model (free and fixed), float64.
    slots : tuple of (name, index or None)
        Where each entry of ``theta`` goes in ``base``.
    """

    labels: tuple
    theta: np.ndarray
    covariance: np.ndarray
    base: dict
    slots: tuple

    def params(self, theta):
        """The model's parameter dict with the free entries taken from ``theta`` (traceable)."""
        out = {name: jnp.asarray(value) for name, value in self.base.items()}
        for i, (name, index) in enumerate(self.slots):
            if index is None:
                out[name] = theta[i]
            else:
                out[name] = out[name].at[index].set(theta[i])
        return out


def fit_vector(result) -> FitVector:
    """The :class:`FitVector` of a :class:`microfit.FitResult`.

    Parameters
    ----------
    result : microfit.FitResult
        A fit (e.g. from :func:`microfit.load_fit`).

    Returns
    -------
    FitVector
    """
    model = result.model
    names = model.param_names + model.optional_param_names
    base = {}
    for name in names:
        if name in result.params:
            base[name] = np.asarray(result.params[name], dtype=np.float64)
    labels = tuple(result.covariance_names)
    slots, theta = [], []
    for label in labels:
        match = _LABEL.match(label)
        if match is None or match["name"] not in base:
            raise ValueError(f"covariance label {label!r} names no parameter of {model!r}")
        name = match["name"]
        index = None if match["index"] is None else int(match["index"])
        if index is None and base[name].ndim == 1:
            index = 0
        slots.append((name, index))
        theta.append(float(base[name] if index is None else base[name][index]))
    cov = np.asarray(result.covariance, dtype=np.float64).reshape(len(labels), len(labels))
    return FitVector(labels, np.asarray(theta, dtype=np.float64), cov, base, tuple(slots))


class Propagated(NamedTuple):
    """Exported values with their delta-method standard errors (same keys and shapes)."""

    values: dict
    stderr: dict


def propagate(convert, vector: FitVector) -> Propagated:
    """Values ``convert(params)`` and their standard errors ``sqrt(diag(J C J^T))``.

    Parameters
    ----------
    convert : callable
        ``params dict -> dict of scalars / arrays``, written in ``jax.numpy``.
    vector : FitVector

    Returns
    -------
    Propagated
        Host (numpy / float) values and standard errors; a fit without free parameters
        gives standard errors 0.
    """
    theta = jnp.asarray(vector.theta)

    def flat(t):
        return jax.flatten_util.ravel_pytree(convert(vector.params(t)))[0]

    # One compiled program for the values and the Jacobian (eagerly, every jnp operation of
    # the conversion would be compiled on its own).
    if theta.size:
        values, jac = jax.jit(lambda t: (convert(vector.params(t)), jax.jacfwd(flat)(t)))(theta)
        jac = np.asarray(jac, dtype=np.float64)
        var = np.einsum("ij,jk,ik->i", jac, vector.covariance, jac)
        err = np.sqrt(np.clip(var, 0.0, None))
    else:
        values = jax.jit(lambda t: convert(vector.params(t)))(theta)
        err = np.zeros(flat(theta).shape)
    _, unravel = jax.flatten_util.ravel_pytree(values)
    return Propagated(_host(values), _host(unravel(jnp.asarray(err))))


def _host(tree):
    out = {}
    for key, value in tree.items():
        arr = np.asarray(value, dtype=np.float64)
        out[key] = float(arr) if arr.ndim == 0 else arr
    return out
