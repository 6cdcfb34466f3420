"""The free-parameter vector of a fit: which parameters, in which order, how many entries.

The solver works on the free parameters mapped to unconstrained reals
(:mod:`microfit.params`); fixed parameters are data, not variables (:func:`as_fixed`).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ..params import SPECS, Label, d_from_unconstrained, from_unconstrained, to_unconstrained

__all__ = ["Layout", "as_fixed", "layout_for", "pack_values", "pack_jit"]


@dataclass(frozen=True)
class Layout:
    """Static description of the free-parameter vector: names and sizes, in order."""

    names: tuple
    sizes: tuple

    @property
    def size(self):
        return sum(self.sizes)

    @property
    def entry_names(self):
        """The parameter name of every entry of the vector."""
        return tuple(name for name, size in zip(self.names, self.sizes) for _ in range(size))

    @property
    def bounded(self):
        """Per entry, whether its transform has bounds (every parameter but ``rotation``)."""
        return tuple(name != "rotation" for name in self.entry_names)

    @property
    def entries(self):
        """One :class:`~microfit.params.Label` per entry of the vector."""
        out = []
        for name, size in zip(self.names, self.sizes):
            colour = SPECS[name].colour
            out += [Label(name, i) for i in range(size)] if colour else [Label(name)]
        return tuple(out)

    @property
    def labels(self):
        """One label per entry of the vector, e.g. ``("alpha", "f0[0]", "f0[1]", "f0[2]")``."""
        return tuple(str(label) for label in self.entries)

    def split(self, z):
        """The vector as ``{name: slice of z}`` (scalars 0-d, colours 1-d)."""
        out, start = {}, 0
        for name, size in zip(self.names, self.sizes):
            part = z[start : start + size]
            out[name] = part if SPECS[name].colour else part[0]
            start += size
        return out

    def unpack(self, z, fixed):
        """Constrained parameter dict from the unconstrained vector and the fixed values."""
        params = dict(fixed)
        for name, zi in self.split(z).items():
            params[name] = from_unconstrained(name, zi)
        return params

    def pack(self, params):
        """Unconstrained vector from a (constrained) parameter dict."""
        parts = [
            jnp.atleast_1d(to_unconstrained(name, jnp.asarray(params[name])))
            for name in self.names
        ]
        return jnp.concatenate(parts) if parts else jnp.zeros((0,))

    def jacobian_diag(self, z):
        """``dp/dz`` for every entry (the transforms act element-wise)."""
        parts = [
            jnp.atleast_1d(d_from_unconstrained(name, zi)) for name, zi in self.split(z).items()
        ]
        return jnp.concatenate(parts)


def pack_values(params, *, layout):
    """:meth:`Layout.pack` as a program (jitted: :data:`pack_jit`; one dispatch instead of
    one per transform)."""
    return layout.pack(params)


#: :func:`pack_values`, jitted (call it through :func:`._compile.call`).
pack_jit = jax.jit(pack_values, static_argnames="layout")


def layout_for(model, fixed, n_channels):
    """The :class:`Layout` of ``model``'s parameters that are not in ``fixed``."""
    free = [n for n in model.param_names if n not in fixed]
    return Layout(tuple(free), tuple(n_channels if SPECS[n].colour else 1 for n in free))


def as_fixed(model, fix, n_channels):
    """Validated fixed values ``{name: float64 array}`` (colours broadcast to the channels).

    Raises ``ValueError`` for a name that is not a parameter of ``model``, a colour given for
    a scalar, or a value outside the parameter's bounds.
    """
    fixed = {}
    for name, value in (fix or {}).items():
        allowed = model.param_names + model.optional_param_names
        if name not in allowed:
            raise ValueError(
                f"cannot fix {name!r}: not a parameter of {model!r}; its parameters: "
                + ", ".join(allowed)
            )
        arr = np.asarray(value, dtype=np.float64)
        if SPECS[name].colour:
            arr = np.broadcast_to(np.atleast_1d(arr), (n_channels,)).copy()
        elif arr.ndim != 0:
            raise ValueError(f"fixed {name} must be a scalar, got {value!r}")
        spec = SPECS[name]
        if name != "rotation" and (np.any(arr < spec.lower) or np.any(arr > spec.upper)):
            raise ValueError(f"fixed {name}={value!r} is outside [{spec.lower}, {spec.upper}]")
        fixed[name] = arr
    return fixed
