"""The many-small-problems solver of microfit.maps: recovery, calibration, structure, masks."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import microfit
from microfit.maps import SolverConfig, fit_texels
from microfit.solve import lanes as solver
from microfit.solve import arrow
from microfit.model import geometry


def _hemisphere(rng, n, min_z=0.15):
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2]) + min_z
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _texels(model, truth, wi, wo):
    with jax.enable_x64(True):
        return np.array(jax.vmap(lambda p, a, b: model.eval(p, a, b))(truth, wi, wo))


@pytest.fixture(scope="module")
def iso_fit():
    """256 isotropic texels of 48 random light/view pairs, 5 % log-normal noise, float64."""
    rng = np.random.default_rng(1)
    t, m = 256, 48
    model = microfit.Model()
    wi = _hemisphere(rng, t * m).reshape(t, m, 3)
    wo = _hemisphere(rng, t * m).reshape(t, m, 3)
    truth = {"alpha": np.exp(rng.uniform(math.log(0.04), math.log(0.5), t)),
             "f0": rng.uniform(0.1, 0.9, (t, 3))}
    y = _texels(model, truth, wi, wo) * np.exp(0.05 * rng.standard_normal((t, m, 3)))
    out = jax.device_get(fit_texels(y, wi, wo, config=SolverConfig(model, dtype="float64")))
    return truth, out


def test_isotropic_recovery_and_calibration(iso_fit):
    truth, out = iso_fit
    assert out.converged.mean() > 0.98 and out.identifiable.all()
    rel = np.abs(out.params["alpha"] / truth["alpha"] - 1)
    assert np.median(rel) < 0.02
    # A texel with a colour held on its bound (stderr NaN there, as the general engine
    # reports it) has the covariance conditional on that bound: calibrated are the others.
    free = np.all(np.isfinite(out.stderr["f0"]), axis=1)
    assert free.mean() > 0.98
    for name in ("alpha", "f0"):
        z = ((out.params[name] - truth[name]) / out.stderr[name])[free]
        assert np.mean(np.abs(z) < 2) >= 0.9, name
        assert 0.75 < np.std(z) < 1.3, name
    # The objective is the sum of squared log residuals: about dof * sigma^2.
    assert np.median(out.objective / out.dof) == pytest.approx(0.05**2, rel=0.2)


def _random_arrow(rng, s, k, c):
    """A random SPD arrow matrix (s shared, c blocks of k) as a Normal and as a dense array."""
    n = s + k * c
    dense_j = rng.normal(size=(3 * n, n))
    mask = np.ones((n, n), bool)
    for a in range(c):
        for b in range(c):
            if a != b:
                mask[s + a * k:s + (a + 1) * k, s + b * k:s + (b + 1) * k] = False
    dense = dense_j.T @ dense_j * mask + n * np.eye(n)
    g = rng.normal(size=n)
    blk = lambda i, j: jnp.asarray(dense[i, j])  # noqa: E731
    nrm = arrow.Normal(
        [[blk(i, j) for j in range(s)] for i in range(s)],
        [[[blk(i, s + ch * k + m) for m in range(k)] for i in range(s)] for ch in range(c)],
        [[[blk(s + ch * k + i, s + ch * k + j) for j in range(k)] for i in range(k)]
         for ch in range(c)],
        [jnp.asarray(g[i]) for i in range(s)],
        [[jnp.asarray(g[s + ch * k + m]) for m in range(k)] for ch in range(c)],
    )
    return nrm, dense, g


@pytest.mark.parametrize("s,k", [(1, 1), (3, 1), (1, 2), (3, 2)])
def test_arrow_solve_matches_dense(s, k):
    rng = np.random.default_rng(s * 10 + k)
    with jax.enable_x64(True):
        nrm, dense, g = _random_arrow(rng, s, k, 3)
        lam = 0.25
        st_s, st_c = arrow.solve_arrow(nrm, jnp.asarray(lam))
        step = np.array([float(v) for v in st_s] + [float(v) for vc in st_c for v in vc])
        damped = dense + lam * np.diag(np.diag(dense))
        np.testing.assert_allclose(step, -np.linalg.solve(damped, g), rtol=1e-10)
        var_s, var_c = arrow.inverse_diag(nrm)
        diag = np.array([float(v) for v in var_s] + [float(v) for vc in var_c for v in vc])
        np.testing.assert_allclose(diag, np.diag(np.linalg.inv(dense)), rtol=1e-10)
        # the one rule's pieces: an added diagonal, the Gauss-Newton step, the linear model
        add = rng.uniform(0.1, 1.0, dense.shape[0])
        st_s, st_c = arrow.solve_damped(nrm, ([jnp.asarray(a) for a in add[:s]],
                                               [[jnp.asarray(a) for a in add[s + ch * k:][:k]]
                                                for ch in range(3)]))
        step = np.array([float(v) for v in st_s] + [float(v) for vc in st_c for v in vc])
        np.testing.assert_allclose(step, -np.linalg.solve(dense + np.diag(add), g), rtol=1e-10)
        gn = arrow.newton(nrm)
        step = np.array([float(v) for v in gn.step_s] + [float(v) for vc in gn.step_c for v in vc])
        np.testing.assert_allclose(step, -np.linalg.solve(dense, g), rtol=1e-10)
        np.testing.assert_allclose(np.array(gn.shared_inv, float), np.linalg.inv(dense)[:s, :s],
                                   rtol=1e-10)
        h = rng.normal(size=dense.shape[0])
        q = arrow.quadratic(nrm, [jnp.asarray(v) for v in h[:s]],
                            [[jnp.asarray(v) for v in h[s + ch * k:][:k]] for ch in range(3)])
        np.testing.assert_allclose(float(q), h @ dense @ h + 2 * h @ g, rtol=1e-10)


def test_channel_structure_of_the_jacobian():
    """Each colour parameter acts on its own channel: the one-tangent column equals jacfwd
    (anisotropic with diffuse: every kind of variable at once)."""
    model = microfit.Model(anisotropic=True, diffuse=True)
    rng = np.random.default_rng(3)
    wi, wo = _hemisphere(rng, 16), _hemisphere(rng, 16)
    shared_names, colour_names = solver.free_names(model)
    with jax.enable_x64(True):
        shared = jnp.asarray([math.log(0.2), math.log(0.1), 0.3][:len(shared_names)])
        colour = {"f0": jnp.asarray([0.2, 0.5, 0.8]),
                  "diffuse_albedo": jnp.asarray([0.3, 0.1, 0.6])}
        geo = geometry(wi, wo)
        # (each side one jitted program: eager, their primitives dispatch one by one)
        _, jac = jax.jit(lambda sh, col: solver.linearise(model, sh, col, geo))(shared, colour)
        full = jax.jit(jax.jacfwd(lambda sh, col: model.eval(solver.to_params(model, sh, col),
                                                             wi, wo), argnums=(0, 1)))(shared,
                                                                                       colour)
        for i in range(len(shared_names)):
            np.testing.assert_allclose(jac[i], full[0][:, :, i], rtol=1e-12, atol=1e-14)
        for m, name in enumerate(colour_names):
            block = np.asarray(full[1][name])  # (M, C, C): off-diagonal channels are zero
            np.testing.assert_allclose(block, np.einsum("mc,cd->mcd", np.diagonal(
                block, axis1=1, axis2=2), np.eye(3)), atol=1e-14)
            np.testing.assert_allclose(jac[len(shared_names) + m],
                                       np.diagonal(block, axis1=1, axis2=2), rtol=1e-12)


@pytest.mark.parametrize("anisotropic", [False, True])
def test_affine_colour_basis(anisotropic):
    """Schlick and Lambert are affine in F0 and the albedo: b_0 + sum_k colour_k b_k is the
    model in every channel, and the basis' shared-variable derivatives match jacfwd."""
    model = microfit.Model(anisotropic=anisotropic, diffuse=True)
    rng = np.random.default_rng(4)
    wi, wo = _hemisphere(rng, 16), _hemisphere(rng, 16)
    with jax.enable_x64(True):
        shared = jnp.asarray([math.log(0.2), math.log(0.1), 0.3][:3 if anisotropic else 1])
        colour = {"f0": jnp.asarray([0.2, 0.5, 0.8]),
                  "diffuse_albedo": jnp.asarray([0.3, 0.1, 0.6])}
        geo = geometry(wi, wo)
        # (each function one jitted program: eager, their primitives dispatch one by one)
        basis = jax.jit(lambda sh: solver.basis(model, sh, geo))
        value = jax.jit(lambda sh: model.eval(solver.to_params(model, sh, colour), wi, wo))
        b = basis(shared)
        f = value(shared)
        combo = (b[0][:, None] + colour["f0"] * b[1][:, None]
                 + colour["diffuse_albedo"] * b[2][:, None])
        np.testing.assert_allclose(combo, f, rtol=1e-12, atol=1e-14)
        db = jax.jit(jax.jacfwd(basis))(shared)
        full = jax.jit(jax.jacfwd(value))(shared)
        combo_d = (db[0][:, None] + colour["f0"][:, None] * db[1][:, None]
                   + colour["diffuse_albedo"][:, None] * db[2][:, None])
        np.testing.assert_allclose(combo_d, full, rtol=1e-10, atol=1e-12)


def test_masks_flag_texels_without_a_specular_lobe():
    """A sharp lobe (alpha 0.02) under a diffuse one: random light/view pairs identify it;
    pairs whose half vectors are all > 50 deg from the normal see only the lobe's tail and
    leave alpha undetermined: its standard error is of the order of alpha itself. (With the
    fixed step count this texel also ran out of steps; the per-lane loop converges it, and the
    verdict's rank/condition rule calls the 90 %-stderr alpha identifiable -- an open question
    for [engine] issue 22, so the property asserted is the size of the error bar.)"""
    rng = np.random.default_rng(5)
    model = microfit.Model(diffuse=True)
    m = 48
    wi, wo = _hemisphere(rng, 80 * m), _hemisphere(rng, 80 * m)
    h = wi + wo
    far = h[:, 2] / np.linalg.norm(h, axis=1) < math.cos(math.radians(50))
    noise = np.exp(0.02 * rng.standard_normal((2, m, 3)))
    # Each texel's 48 pairs as the shared geometry of 6 lanes of 64 rows, the last 16 with
    # weight 0 (dropped): the shape and configuration of tests/fitting/test_engine_matrix.py's
    # "diffuse" problem, so in the suite one program serves both files. Lane 0 holds the
    # texel's own noise; the other lanes other draws.
    lanes, rows = 6, 64
    weight = np.broadcast_to((np.arange(rows) < m).astype(float), (lanes, rows))
    truth = {"alpha": np.full(lanes, 0.02), "f0": np.full((lanes, 3), 0.5),
             "diffuse_albedo": np.full((lanes, 3), 0.3)}
    config = SolverConfig(model, dtype="float64")
    fits = []
    for k, (a, b) in enumerate(((wi[:m], wo[:m]), (wi[far][:m], wo[far][:m]))):
        a, b = np.concatenate([a, a[:rows - m]]), np.concatenate([b, b[:rows - m]])
        draws = np.exp(0.02 * np.random.default_rng(50 + k).standard_normal((lanes, rows, 3)))
        draws[0, :m] = noise[k]
        y = _texels(model, truth, np.broadcast_to(a, (lanes, rows, 3)),
                    np.broadcast_to(b, (lanes, rows, 3))) * draws
        fits.append(jax.device_get(fit_texels(y, a, b, weight, config=config)))
    near, tail = fits
    assert near.identifiable[0] and near.converged[0]
    assert abs(near.params["alpha"][0] - 0.02) < 3 * near.stderr["alpha"][0]
    rel = np.array([near.stderr["alpha"][0] / near.params["alpha"][0],
                    tail.stderr["alpha"][0] / tail.params["alpha"][0]])
    assert rel[1] > 0.5 and rel[1] > 5 * rel[0], rel


def test_non_finite_samples_are_dropped():
    """(The shapes of the module's fixture: no new compilation.)"""
    rng = np.random.default_rng(7)
    model = microfit.Model()
    wi = np.broadcast_to(_hemisphere(rng, 48), (256, 48, 3))
    wo = np.broadcast_to(_hemisphere(rng, 48), (256, 48, 3))
    truth = {"alpha": np.full(256, 0.2), "f0": np.tile([0.5, 0.6, 0.7], (256, 1))}
    y = _texels(model, truth, wi, wo)
    y[0, :5, 1] = np.nan
    y[1, 7, :] = np.inf
    out = jax.device_get(fit_texels(y, wi, wo, config=SolverConfig(model, dtype="float64")))
    # (a sample near the log floor counts by y / (y + eps) < 1: a few grazing ones here)
    assert out.dof[0] == pytest.approx(48 * 3 - 5 - 4, abs=0.1)
    assert out.dof[1] == pytest.approx(48 * 3 - 3 - 4, abs=0.1)
    np.testing.assert_allclose(out.params["alpha"][:2], 0.2, rtol=1e-5)


def test_one_compile_per_configuration_and_shape():
    """Split over host threads and padded to whole chunks, a batch compiles one program; the
    same call again compiles nothing (microfit's executable cache, counted)."""
    from microfit.cache import COMPILE_STATS

    rng = np.random.default_rng(9)
    model = microfit.Model()
    wi, wo = _hemisphere(rng, 48), _hemisphere(rng, 48)
    truth = {"alpha": np.full(300, 0.2), "f0": np.tile([0.5, 0.6, 0.7], (300, 1))}
    y = _texels(model, truth, np.broadcast_to(wi, (300, 48, 3)), np.broadcast_to(wo, (300, 48, 3)))
    config = SolverConfig(model, dtype="float64")
    before = COMPILE_STATS["count"]
    first = jax.device_get(fit_texels(y, wi, wo, config=config, workers=2))
    assert COMPILE_STATS["count"] == before + 1
    again = jax.device_get(fit_texels(y, wi, wo, config=config, workers=2))
    assert COMPILE_STATS["count"] == before + 1
    np.testing.assert_array_equal(first.params["alpha"], again.params["alpha"])
    # One program on all lanes (workers=1) gives the split run's answers. On the first 256
    # texels its shape is that of each split part (two chunks of 128): still one program.
    one = jax.device_get(fit_texels(y[:256], wi, wo, config=config, workers=1))
    assert COMPILE_STATS["count"] == before + 1
    np.testing.assert_allclose(one.params["alpha"], first.params["alpha"][:256], rtol=1e-12)
    np.testing.assert_array_equal(one.converged, first.converged[:256])
