"""One verdict for every road: problems x entry points give the same answer.

Each problem is a handful of small tables on one shared geometry; each entry point
(``fit``, ``fit_batch(engine="general")``, ``fit_batch(engine="texels")``, ``fit_texels``)
must reach the same optimum (within 0.05 standard errors), the same converged flags and the
same standard errors (1e-3 relative) as the general engine. Tables of 64 rows, few tables
per problem: the programs dominate the cost (each model configuration is its own programs
today), so each problem compiles once per engine; float32 is tests/fitting/test_float32.py's.
"""

import jax
import numpy as np
import pytest

import microfit
from microfit.frames import uniform_hemisphere
from microfit.maps import SolverConfig, fit_texels
from microfit.solve import StackedFit

ROWS, NOISE = 64, 0.05  # (64 rows: the row bucket of tests/fitting/test_batch_engine.py)


def _tables(model, n, seed, alpha=(0.06, 0.4), same_direction=False, f0=None):
    """``n`` tables sharing one random geometry (or one repeated direction pair: nothing
    separates alpha from F0 then), truths away from every bound."""
    rng = np.random.default_rng(seed)
    wi = uniform_hemisphere(ROWS, rng, min_elevation_deg=10.0)
    wo = uniform_hemisphere(ROWS, rng, min_elevation_deg=10.0)
    if same_direction:
        wi, wo = np.repeat(wi[:1], ROWS, 0), np.repeat(wo[:1], ROWS, 0)
    lo, hi = np.log(alpha[0]), np.log(alpha[1])
    if model.anisotropic:
        ax = np.exp(rng.uniform(lo, hi, n))
        truth = {"alpha_x": ax, "alpha_y": ax * rng.uniform(0.4, 0.8, n),
                 "rotation": rng.uniform(-1.0, 1.0, n)}
    else:
        truth = {"alpha": np.exp(rng.uniform(lo, hi, n))}
    truth["f0"] = rng.uniform(0.2, 0.8, (n, 3)) if f0 is None else np.full((n, 3), f0)
    if model.diffuse:
        truth["diffuse_albedo"] = rng.uniform(0.1, 0.4, (n, 3))
    with jax.enable_x64(True):
        f = np.asarray(jax.vmap(model.eval, in_axes=(0, None, None))(truth, wi, wo))
    y = f * np.exp(NOISE * rng.standard_normal(f.shape))
    return [microfit.MeasurementTable.from_arrays(wi, wo, y[i]) for i in range(n)], y, wi, wo


PROBLEMS = {
    "iso ggx": (microfit.Model(), {}),
    "aniso ggx": (microfit.Model(anisotropic=True), {}),
    "iso beckmann": (microfit.Model(ndf="beckmann"), {}),
    "diffuse": (microfit.Model(diffuse=True), {}),
}


def _same(ref, other, conv, name):
    for p in other.params:
        se = np.asarray(ref.stderr[p])[conv]
        d = np.abs(np.asarray(other.params[p])[conv] - np.asarray(ref.params[p])[conv])
        assert np.all(d < 0.05 * se), (name, p, np.max(d / se))
        np.testing.assert_allclose(np.asarray(other.stderr[p])[conv], se, rtol=1e-3,
                                   err_msg=f"{name}: {p}")


@pytest.mark.parametrize("problem", list(PROBLEMS))
def test_entry_points_agree(problem):
    """fit_batch on both engines and fit_texels: the same flags, optimum and stderr."""
    model, opts = PROBLEMS[problem]
    dtype = opts.get("dtype", "float64")
    tables, y, wi, wo = _tables(model, 6, seed=len(problem))
    ref = microfit.fit_batch(tables, model, engine="general", **opts)
    lanes = microfit.fit_batch(tables, model, engine="texels", **opts)
    assert ref.converged.all(), problem
    np.testing.assert_array_equal(lanes.converged, ref.converged)
    np.testing.assert_array_equal(lanes.identifiable, ref.identifiable)
    np.testing.assert_allclose(lanes.dof, ref.dof, rtol=1e-12, err_msg=problem)
    _same(ref, lanes, ref.converged, problem + " fit_batch texels")
    tx = jax.device_get(fit_texels(y, wi, wo, config=SolverConfig(model, dtype=dtype)))
    assert np.all(tx.converged) and np.all(tx.identifiable), problem
    for p in tx.params:  # the lane engine's own stderr maps: the same optimum and errors
        se = np.asarray(ref.stderr[p])
        if p == "rotation":  # (the lane engine wraps it the same way)
            d = np.abs(np.angle(np.exp(2j * (tx.params[p] - ref.params[p]))) / 2)
        else:
            d = np.abs(tx.params[p] - ref.params[p])
        tol = 0.1 if dtype == "float32" else 0.05
        assert np.all(d < tol * se), (problem, p, np.max(d / se))
        np.testing.assert_allclose(tx.stderr[p], se, rtol=1e-2 if dtype == "float32" else 1e-3,
                                   err_msg=f"{problem}: fit_texels {p}")
    # One stacked record from every engine, and one variance inflation factor: the verdict's
    # of the re-linearised lane solutions is the lane engine's own; the general optimum's
    # (within 0.05 SE of it) nearly so. (Anisotropic: the lane variables mix the model's.)
    assert type(ref.fit) is type(lanes.fit) is type(tx) is StackedFit
    if not model.anisotropic:
        np.testing.assert_allclose(lanes.max_vif, tx.max_vif,
                                   rtol=1e-3 if dtype == "float32" else 1e-6, err_msg=problem)
        np.testing.assert_allclose(ref.max_vif, lanes.max_vif, rtol=2e-2, err_msg=problem)


def test_single_fit_and_fixed_parameter_agree_with_the_batch():
    """microfit.fit on each table equals fit_batch's general engine, also with a fixed
    parameter (the lane engine does not serve fixed parameters: it says why)."""
    model = microfit.Model(diffuse=True)
    # (F0 = 0.5: the fixed value is right; 6 tables: the shapes of the diffuse problem, whose
    # fit_batch programs serve the unfixed batch here; the diffuse model with F0 fixed is the
    # configuration of tests/fitting/test_fit.py::test_fixed_parameter, whose single-fit
    # programs serve the fixed fits here)
    tables, *_ = _tables(model, 6, seed=7, f0=0.5)
    for fix in (None, {"f0": [0.5, 0.5, 0.5]}):
        ref = microfit.fit_batch(tables, model, fix=fix, engine="general")
        fits = [microfit.fit(t, model, fix=fix) for t in tables]
        conv = np.array([f.converged for f in fits])
        np.testing.assert_array_equal(conv, ref.converged)
        np.testing.assert_allclose(ref.dof, [f.diagnostics["identifiability"]["dof"]
                                             for f in fits], rtol=1e-12)
        np.testing.assert_allclose(ref.objective, [f.diagnostics["objective"] for f in fits],
                                   rtol=1e-6)
        for p in ref.params:
            got = np.stack([np.asarray(f.params[p]) for f in fits])
            se = np.asarray(ref.stderr[p])
            tol = 0.05 * np.nan_to_num(se, nan=0.0) + 1e-12
            assert np.all(np.abs(got - ref.params[p]) <= tol), p
    with pytest.raises(ValueError, match="fixed parameters"):
        microfit.fit_batch(tables, model, fix={"f0": [0.5, 0.5, 0.5]}, engine="texels")


def test_unidentifiable_is_flagged_by_every_entry_point():
    """One direction pair repeated: alpha and F0 are not separable; no entry point calls
    that converged."""
    model = microfit.Model()
    # (6 tables: the shapes of test_entry_points_agree["iso ggx"], whose programs serve here)
    tables, y, wi, wo = _tables(model, 6, seed=3, same_direction=True)
    ref = microfit.fit_batch(tables, model, engine="general")
    lanes = microfit.fit_batch(tables, model, engine="texels")
    tx = jax.device_get(fit_texels(y, wi, wo, config=SolverConfig(model, dtype="float64")))
    assert not ref.converged.any() and not lanes.converged.any()
    assert not ref.identifiable.any() and not lanes.identifiable.any()
    assert not np.any(np.asarray(tx.converged) & np.asarray(tx.identifiable))
