"""The ``microfit.fit/1`` JSON export (:mod:`microfit.io.fit_json`) and its JSON Schema."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import platform

import jax
import jsonschema
import numpy as np
import optimistix
import pytest

import microfit
from fit_cases import fit_quiet, recovery_case, synth
from microfit.fitting import lsq
from microfit.fitting.result import FitResult, fit_to_dict
from microfit.io import fit_json

SCHEMA = json.loads(fit_json.SCHEMA_PATH.read_text())


@pytest.fixture(scope="module")
def csv_table(tmp_path_factory):
    """A copper table written to CSV and read back (so the fit has a path and a sha256)."""
    table, truth = recovery_case("ggx-iso", noise="lognormal:sigma=0.01", seed=3)
    path = tmp_path_factory.mktemp("data") / "copper.csv"
    table.to_csv(path)
    return microfit.MeasurementTable.read_csv(path), truth, path


@pytest.fixture(scope="module")
def fits(csv_table):
    """Fits of every kind the export must handle (iso, aniso, diffuse, fixed, at a bound)."""
    table, truth, _ = csv_table
    out = {"iso": fit_quiet(table, truth.model)[0]}
    t, tr = recovery_case("ggx-aniso-rotated", noise="lognormal:sigma=0.01", seed=3)
    out["aniso"] = fit_quiet(t, tr.model)[0]
    t, tr = recovery_case("ggx-iso-diffuse", noise="lognormal:sigma=0.01", seed=5)
    out["diffuse"] = fit_quiet(t, tr.model)[0]
    out["fixed"] = fit_quiet(t, tr.model, fix={"f0": 0.04})[0]
    t, tr = synth("gold", noise="lognormal:sigma=0.01", seed=13)
    out["bound"] = fit_quiet(t, tr.model)[0]
    return out


def _doc(result, tmp_path, name="fit.json"):
    path = tmp_path / name
    result.to_json(path)
    text = path.read_text()
    return json.loads(text, parse_constant=_no_constant), text, path


#: The diagnostics every document carries (the schema requires them), for hand-built results.
_DIAGNOSTICS = {"converged": True, "message": "built by hand", "steps": 0, "residual_rms": 0.0,
                "loss": "log", "solver": "lm"}


def _no_constant(name):
    raise AssertionError(f"non-standard JSON constant {name} written")


# --------------------------------------------------------------------------- schema, fields


@pytest.mark.parametrize("kind", ["iso", "aniso", "diffuse", "fixed", "bound"])
def test_validates_against_schema(fits, kind, tmp_path):
    doc, _, _ = _doc(fits[kind], tmp_path)
    jsonschema.Draft202012Validator.check_schema(SCHEMA)
    jsonschema.Draft202012Validator(SCHEMA).validate(doc)


def test_schema_rejects_broken_documents(fits, tmp_path):
    """The schema is not vacuous: removing or mistyping a required field fails it."""
    doc, _, _ = _doc(fits["iso"], tmp_path)
    validator = jsonschema.Draft202012Validator(SCHEMA)
    broken = [
        lambda d: d.pop("software"),
        lambda d: d["parameters"].pop("alpha_x"),
        lambda d: d.__setitem__("schema", "microfit.fit/2"),
        lambda d: d["model"].__setitem__("ndf", "phong"),
        lambda d: d["parameters"]["f0"].__setitem__("value", 0.5),  # a colour must be a list
        lambda d: d["parameters"]["alpha"].__setitem__("value", [0.1]),  # a scalar must not
        lambda d: d["data"].__setitem__("sha256", "xyz"),
        lambda d: d["fit"].pop("converged"),
        lambda d: d["covariance"].pop("matrix"),
    ]
    for i, breaker in enumerate(broken):
        bad = json.loads(json.dumps(doc))
        breaker(bad)
        assert not validator.is_valid(bad), f"broken document {i} validates"


def test_iso_fields(fits, csv_table, tmp_path):
    result = fits["iso"]
    doc, _, _ = _doc(result, tmp_path)
    _, _, csv_path = csv_table
    assert doc["schema"] == "microfit.fit/1"
    assert doc["model"] == {"ndf": "ggx", "anisotropic": False, "masking": "smith-correlated",
                            "fresnel": "schlick", "diffuse": False, "multiscatter": False,
                            "roughness_convention": "squared"}
    p = doc["parameters"]
    alpha = p["alpha"]["value"]
    assert p["alpha_x"]["value"] == p["alpha_y"]["value"] == alpha
    assert p["alpha_x"]["stderr"] == p["alpha_y"]["stderr"] == p["alpha"]["stderr"] > 0
    assert p["alpha_x"]["derived"] and not p["alpha"]["derived"]
    # Perceptual roughness under the stated convention: alpha = r^2 (delta method for stderr).
    assert p["roughness"]["value"] == pytest.approx(math.sqrt(alpha), rel=1e-12)
    assert p["roughness"]["stderr"] == pytest.approx(
        p["alpha"]["stderr"] / (2 * math.sqrt(alpha)), rel=1e-12)
    assert p["roughness"]["derived"]
    for key in ("value", "stderr"):
        assert isinstance(p["f0"][key], list) and len(p["f0"][key]) == 3
    assert p["f0"]["lower"] == 0.0 and p["f0"]["upper"] == 1.0
    assert "rotation" not in p and "diffuse_albedo" not in p
    cov = doc["covariance"]
    assert cov["names"] == ["alpha", "f0[0]", "f0[1]", "f0[2]"]
    matrix = np.array(cov["matrix"], float)
    assert matrix.shape == (4, 4)
    np.testing.assert_allclose(matrix, matrix.T)
    np.testing.assert_allclose(np.sqrt(np.diag(matrix)), [p["alpha"]["stderr"]]
                               + p["f0"]["stderr"], rtol=1e-12)
    np.testing.assert_allclose(np.diag(np.array(cov["correlation"], float)), 1.0)
    fit = doc["fit"]
    for key in ("converged", "message", "steps", "residual_rms", "wall_time_s",
                "compile_time_s", "at_bound", "loss", "solver", "dtype", "n_free"):
        assert key in fit, key
    assert fit["converged"] is True and fit["loss"] == "log" and fit["solver"] == "lm"
    assert doc["data"] == {
        "path": str(csv_path),
        "sha256": hashlib.sha256(csv_path.read_bytes()).hexdigest(),
        "n_samples": 2000,
        "channels": ["r", "g", "b"],
    }
    sw = doc["software"]
    assert sw["microfit"] == microfit.__version__
    assert sw["jax"] == jax.__version__
    assert sw["numpy"] == np.__version__
    assert sw["optimistix"] == optimistix.__version__
    assert sw["python"] == platform.python_version()


def test_aniso_fields(fits, tmp_path):
    doc, _, _ = _doc(fits["aniso"], tmp_path)
    p = doc["parameters"]
    assert doc["model"]["anisotropic"] is True
    assert "alpha" not in p and "roughness" not in p
    assert p["alpha_x"]["value"] >= p["alpha_y"]["value"]
    assert not p["alpha_x"]["derived"]
    for axis in ("x", "y"):
        assert p[f"roughness_{axis}"]["value"] == pytest.approx(
            math.sqrt(p[f"alpha_{axis}"]["value"]), rel=1e-12)
    assert -math.pi / 2 < p["rotation"]["value"] <= math.pi / 2
    assert p["rotation"]["value"] == pytest.approx(math.radians(30.0), abs=0.05)
    assert p["rotation"]["stderr"] > 0
    assert doc["covariance"]["names"][:3] == ["alpha_x", "alpha_y", "rotation"]


def test_diffuse_and_fixed_fields(fits, tmp_path):
    doc, _, _ = _doc(fits["diffuse"], tmp_path, "diffuse.json")
    p = doc["parameters"]
    assert doc["model"]["diffuse"] is True
    assert len(p["diffuse_albedo"]["value"]) == len(p["diffuse_albedo"]["stderr"]) == 3
    assert p["diffuse_albedo"]["fixed"] is False
    doc, _, _ = _doc(fits["fixed"], tmp_path, "fixed.json")
    p = doc["parameters"]
    assert p["f0"] == dict(p["f0"], value=[0.04] * 3, stderr=[0.0] * 3, fixed=True)
    assert not any(name.startswith("f0") for name in doc["covariance"]["names"])


def test_roughness_convention_linear():
    """Under ``alpha = r`` the exported roughness equals alpha."""
    table, truth = recovery_case("ggx-iso", noise="lognormal:sigma=0.01", seed=3)
    model = microfit.Model(roughness_convention="linear")
    layout = lsq.Layout(("alpha", "f0"), (1, 3))
    z = np.asarray(layout.pack({"alpha": 0.25, "f0": np.array([0.9, 0.6, 0.5])}))
    cov = np.diag([1e-6, 1e-4, 1e-4, 1e-4])
    result = FitResult.build(model, layout, z, cov, {}, table, _DIAGNOSTICS)
    assert result.params["alpha"] == pytest.approx(0.25, rel=1e-12)
    assert result.params["roughness"] == pytest.approx(0.25, rel=1e-12)
    assert result.stderr["roughness"] == pytest.approx(result.stderr["alpha"], rel=1e-12)
    doc = fit_to_dict(result)
    assert doc["model"]["roughness_convention"] == "linear"
    assert doc["parameters"]["roughness"]["value"] == doc["parameters"]["alpha"]["value"]


def test_derived_entries_of_a_fixed_alpha_are_fixed(tmp_path):
    """Fixing alpha fixes alpha_x, alpha_y and roughness (derived from it) too; load_fit
    reads back the fixed parameters only, not the derived entries."""
    table, truth = recovery_case("ggx-iso")
    layout = lsq.Layout(("f0",), (3,))
    z = np.asarray(layout.pack({"f0": np.array([0.9, 0.6, 0.5])}))
    result = FitResult.build(truth.model, layout, z, np.diag([1e-4] * 3),
                             {"alpha": np.asarray(0.09)}, table, _DIAGNOSTICS)
    doc = fit_to_dict(result)
    p = doc["parameters"]
    for name in ("alpha", "alpha_x", "alpha_y", "roughness"):
        assert p[name]["fixed"] is True and p[name]["stderr"] == 0.0, name
    assert p["f0"]["fixed"] is False
    path = tmp_path / "fixed-alpha.json"
    result.to_json(path)
    assert microfit.load_fit(path).fixed == ("alpha",)


# --------------------------------------------------------------------------- load_fit


@pytest.mark.parametrize("kind", ["iso", "aniso", "diffuse", "fixed", "bound"])
def test_load_fit_round_trip(fits, kind, tmp_path):
    result = fits[kind]
    _, _, path = _doc(result, tmp_path)
    loaded = microfit.load_fit(path)
    assert loaded.model == result.model
    assert set(loaded.params) == set(result.params)
    for name, value in result.params.items():
        np.testing.assert_array_equal(loaded.params[name], value, err_msg=name)
        np.testing.assert_array_equal(loaded.stderr[name], result.stderr[name], err_msg=name)
    np.testing.assert_array_equal(loaded.covariance, result.covariance)
    assert loaded.covariance_names == tuple(result.covariance_names)
    assert set(loaded.fixed) == set(result.fixed)
    assert loaded.converged == result.converged
    assert loaded.data == result.data
    # The rebuilt model and parameters evaluate identically (bit for bit).
    table, _ = recovery_case("ggx-iso")
    np.testing.assert_array_equal(np.asarray(loaded.eval(table.wi, table.wo)),
                                  np.asarray(result.eval(table.wi, table.wo)))


def test_load_fit_errors(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not valid JSON"):
        microfit.load_fit(bad)
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"schema": "something/1"}))
    with pytest.raises(ValueError, match="not a microfit.fit/1 document"):
        microfit.load_fit(other)
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps({"schema": "microfit.fit/1", "model": {"ndf": "phong"}}))
    with pytest.raises(ValueError, match="broken.json: 'parameters' is a required property"):
        microfit.load_fit(broken)


# --------------------------------------------------------------------------- writing


def test_nan_written_as_null(fits, tmp_path):
    """Non-finite numbers become null (valid JSON), and read back as NaN."""
    result = fits["iso"]
    odd = dataclasses.replace(
        result,
        params=dict(result.params, alpha=float("nan"), alpha_x=float("nan"),
                    alpha_y=float("nan"), roughness=float("nan")),
        stderr=dict(result.stderr, f0=np.array([np.nan, 0.1, np.inf])),
        covariance=np.full_like(result.covariance, np.nan),
        diagnostics=dict(result.diagnostics, objective=float("inf"),
                         residual_rms=float("nan")),
    )
    doc, text, path = _doc(odd, tmp_path)
    assert "NaN" not in text and "Infinity" not in text
    assert doc["parameters"]["alpha"]["value"] is None
    assert doc["parameters"]["f0"]["stderr"] == [None, 0.1, None]
    assert doc["fit"]["objective"] is None and doc["fit"]["residual_rms"] is None
    assert all(v is None for row in doc["covariance"]["matrix"] for v in row)
    jsonschema.Draft202012Validator(SCHEMA).validate(doc)
    loaded = microfit.load_fit(path)
    assert math.isnan(loaded.params["alpha"])
    np.testing.assert_array_equal(loaded.stderr["f0"], [np.nan, 0.1, np.nan])
    assert np.all(np.isnan(loaded.covariance))


def test_at_bound_stderr_is_null(fits, tmp_path):
    """A parameter on its bound has no Laplace standard error: written as null."""
    result = fits["bound"]
    doc, _, _ = _doc(result, tmp_path)
    if "f0[0]" in doc["fit"]["at_bound"]:
        assert doc["parameters"]["f0"]["stderr"][0] is None
    else:  # the fit itself failed to find the bound: test_fit.py says why
        pytest.fail(f"gold's red F0 not at the bound: {doc['fit']['at_bound']}")


def test_existing_file_not_overwritten(fits, tmp_path):
    path = tmp_path / "fit.json"
    path.write_text("precious")
    with pytest.raises(FileExistsError, match="already exists"):
        fits["iso"].to_json(path)
    assert path.read_text() == "precious"
    fits["iso"].to_json(path, force=True)
    assert json.loads(path.read_text())["schema"] == "microfit.fit/1"


def test_written_atomically(fits, tmp_path, monkeypatch):
    """A crash mid-write leaves neither a partial file nor a temporary file, and an existing
    file (force=True) keeps its old content; a successful write leaves one complete file."""
    path = tmp_path / "fit.json"

    def crash(fd):
        raise OSError("disk full (simulated)")

    with monkeypatch.context() as m:
        m.setattr(os, "fsync", crash)
        with pytest.raises(OSError, match="disk full"):
            fits["iso"].to_json(path)
        assert list(tmp_path.iterdir()) == []
        path.write_text("old")
        with pytest.raises(OSError, match="disk full"):
            fits["iso"].to_json(path, force=True)
        assert path.read_text() == "old"
        assert list(tmp_path.iterdir()) == [path]
    replaced = []
    real_replace = os.replace
    monkeypatch.setattr(os, "replace", lambda a, b: (replaced.append((a, b)),
                                                    real_replace(a, b)))
    fits["iso"].to_json(path, force=True)
    assert len(replaced) == 1 and os.path.dirname(replaced[0][0]) == str(tmp_path)
    assert list(tmp_path.iterdir()) == [path]
    json.loads(path.read_text())
