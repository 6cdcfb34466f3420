"""glTF export, checked by the Khronos validator (npm ``gltf-validator``) and re-read with
``pygltflib``: 0 errors and 0 warnings, and the material inverts to the fit."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import microfit
from microfit import roughness
from microfit.export import gltf
from export_cases import CASES, make_fit
from gltf_files import validate

ROOT = Path(__file__).resolve().parents[2]
GGX_CASES = [c for c in CASES if CASES[c][0].get("ndf", "ggx") == "ggx"]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    folder = tmp_path_factory.mktemp("gltf")
    out = {}
    for label in GGX_CASES:
        # One binary container among them (same material, .glb layout).
        suffix = ".glb" if label == "plastic" else ".gltf"
        out[label] = microfit.export(make_fit(label), "gltf", folder / f"{label}{suffix}")
    return out


def test_validator_reports_no_errors_or_warnings(exported):
    paths = [r.files[0] for r in exported.values()]
    for label, issues in zip(exported, validate(paths)):
        codes = [m["code"] for m in issues["messages"] if m["severity"] <= 1]
        assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, (label, codes)


@pytest.mark.parametrize("label", GGX_CASES)
def test_reread_inverts_to_the_fit(exported, label):
    fit = make_fit(label)
    values = gltf.read(exported[label].files[0])
    if fit.model.anisotropic:
        ax, ay, rot = roughness.gltf_to_alpha(values["roughnessFactor"],
                                              values["anisotropyStrength"],
                                              values["anisotropyRotation"])
        p = fit.params
        # The BRDF is pi-periodic in the rotation; (ax, ay, r) == (ay, ax, r + pi/2).
        if p["alpha_x"] >= p["alpha_y"]:
            want = (p["alpha_x"], p["alpha_y"], p["rotation"])
        else:
            want = (p["alpha_y"], p["alpha_x"], p["rotation"] + math.pi / 2)
        np.testing.assert_allclose([ax, ay], want[:2], rtol=1e-9)
        assert abs(math.remainder(float(rot) - want[2], math.pi)) < 1e-9
    else:
        np.testing.assert_allclose(values["roughnessFactor"] ** 2, fit.params["alpha"],
                                   rtol=1e-9)
    plan = gltf.plan(fit)
    if plan.choices["metal"] and fit.model.fresnel == "schlick":
        np.testing.assert_allclose(values["baseColorFactor"], fit.params["f0"], rtol=1e-9)
    if not plan.choices["metal"]:
        tp = gltf.target_params(plan, values)
        f0 = np.asarray(microfit.fresnel.f0_from_ior(np.asarray(fit.params["eta"]))) if (
            fit.model.fresnel == "dielectric") else fit.params["f0"]
        np.testing.assert_allclose(np.asarray(tp["f0"]), f0, rtol=1e-9)
        np.testing.assert_allclose(values["baseColorFactor"], fit.params["diffuse_albedo"],
                                   rtol=1e-9)


def test_exact_when_the_fit_is_gltf_model(exported):
    # GGX + height-correlated Smith + Schlick, no diffuse: glTF renders the fit itself.
    for label in ("iso-schlick", "aniso-schlick", "aniso-swapped"):
        assert exported[label].fidelity.to_fit.worst < 1e-12


def test_beckmann_is_refused_in_one_line(tmp_path):
    with pytest.raises(gltf.UnsupportedExport) as err:
        microfit.export(make_fit("beckmann"), "gltf", tmp_path / "b.gltf")
    assert "\n" not in str(err.value) and "--refit" in str(err.value)
    assert not list(tmp_path.iterdir())


def test_uncertainty_sidecar_is_the_delta_method(exported):
    result = exported["aniso-schlick"]
    side = json.loads(Path(result.files[-1]).read_text())
    fit = make_fit("aniso-schlick")
    # roughnessFactor = sqrt(alpha_y): d/d alpha_y = 1 / (2 sqrt(alpha_y)).
    want = fit.stderr["alpha_y"] / (2 * math.sqrt(fit.params["alpha_y"]))
    assert side["values"]["roughnessFactor"]["stderr"] == pytest.approx(want, rel=1e-9)
    assert side["values"]["anisotropyRotation"]["stderr"] == pytest.approx(
        fit.stderr["rotation"], rel=1e-9)
    assert side["conventions"]["rotation"].startswith("radians, counter-clockwise")


def test_fidelity_is_stated_on_the_fitted_table(tmp_path):
    # A fit whose data.path / sha256 name the bundled table: the fidelity uses its directions
    # and values (the target vs the data beside the fit vs the data).
    table = ROOT / "examples" / "data" / "gold_goniometer.csv"
    fit = make_fit("iso-schlick")
    fit.data.update(path=str(table), sha256=microfit.MeasurementTable.read_csv(table).sha256,
                    n_samples=1950)
    result = microfit.export(fit, "gltf", tmp_path / "g.gltf")
    assert result.fidelity.directions == "fitted-table" and result.fidelity.n == 1950
    assert result.fidelity.to_data.rel_rms == pytest.approx(result.fidelity.fit_to_data.rel_rms)
    fit.data["sha256"] = "0" * 64  # the table changed since the fit: not used
    other = microfit.export(fit, "gltf", tmp_path / "h.gltf")
    assert other.fidelity.directions == "hemisphere-grid" and other.fidelity.to_data is None
