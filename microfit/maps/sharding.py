"""The texel axis over devices: one mesh axis ``"texels"`` across the local devices.

Texels are independent lanes, so the solver's program partitions without communication:
the lane inputs are placed with ``NamedSharding(mesh, P("texels"))`` and the solver runs
under ``jax.shard_map`` over that mesh, so each device runs the program of its own lanes
with no communication; directions shared by all texels are replicated. Masks are identical
to a one-device run; values agree to the last bits (XLA:CPU compiles the partitioned
program differently: measured 3e-7 absolute in float32, 4e-16 in float64). On CPU,
``XLA_FLAGS=--xla_force_host_platform_device_count=N``
gives ``N`` host devices (set before JAX starts). Several processes or hosts each fit their
own tiles on their local devices (:func:`microfit.maps.fit_maps` with ``distributed=True``).

References
----------
JAX documentation, "Distributed arrays and automatic parallelization" (``jax.sharding``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

__all__ = ["TexelSharding", "texel_sharding"]


class TexelSharding(NamedTuple):
    """``lanes``: split along the leading (texel) axis; ``replicated``: on every device."""

    lanes: NamedSharding
    replicated: NamedSharding
    n_devices: int


def texel_sharding(devices=None):
    """A :class:`TexelSharding` over ``devices`` (default: all local devices)."""
    devices = list(jax.local_devices() if devices is None else devices)
    mesh = Mesh(np.array(devices), ("texels",))
    return TexelSharding(NamedSharding(mesh, P("texels")), NamedSharding(mesh, P()),
                         len(devices))
