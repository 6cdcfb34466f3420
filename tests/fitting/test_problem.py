"""A fit's data (:func:`~microfit.fitting.internals.prepare` and its chunked and stacked
forms): prepared without a program per configuration, with the same geometry as the model's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import microfit
from microfit import cache
from microfit.model import geometry
from microfit.fitting.internals import CHUNK_ROWS, prepare, prepare_chunks, prepare_stacked
from fit_cases import gold_like_table

pytestmark = pytest.mark.precision("float64")


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_preparing_a_fit_compiles_nothing_per_configuration(dtype):
    """Every loss, a fixed set or none, one table, chunks and a stack: no program, but the
    chunks' one row program per column layout and dtype, shared by every loss, fixed set
    and model configuration (compiled, or loaded, at the first chunk)."""
    tables = [gold_like_table(CHUNK_ROWS + 11, seed, sigma=True) for seed in (1, 2)]
    prepare_chunks(tables[0], "log", {}, None, 1.0, dtype)
    before = cache.COMPILE_STATS["count"]
    for loss in ("log", "relative", "cosine", "sigma", "robust"):
        for fixed in ({}, {"alpha": np.asarray(0.2)}):
            prepare(tables[0], loss, fixed, None, 1.0, dtype)
            prepare(tables[0], loss, fixed, None, 1.0, dtype, pad=True)
            prepare_chunks(tables[0], loss, fixed, None, 1.0, dtype)
            prepare_stacked(tables, loss, fixed, None, 1.0, dtype, pad=True)
    assert cache.COMPILE_STATS["count"] == before


def test_the_host_geometry_is_the_models():
    """numpy's geometry equals the traced one (the model's own, under jit) to 1e-15, for
    valid pairs and for pairs below the horizon (replaced by the normal pair in both):
    exactly but for the half vector (XLA's reciprocal square root, 3 ulps) and ``wi . h``
    (4 ulps, measured)."""
    rng = np.random.default_rng(3)
    wi, wo = rng.normal(size=(2, 4096, 3))
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    with jax.enable_x64(True):
        host = geometry(wi, wo, xp=np)
        device = jax.device_get(jax.jit(geometry)(jnp.asarray(wi), jnp.asarray(wo)))
    assert 0 < np.count_nonzero(host.valid) < len(wi)
    for h, d in zip(jax.tree_util.tree_leaves(host), jax.tree_util.tree_leaves(device)):
        assert h.dtype == d.dtype and h.shape == d.shape
        np.testing.assert_allclose(h, d, rtol=1e-15, atol=1e-15)
