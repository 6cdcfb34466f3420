"""OpenPBR export: the MaterialX document validates with the standard libraries loaded, and its
values read back invert to the fit."""

from __future__ import annotations

import math

import numpy as np
import pytest

import microfit
from microfit import roughness
from microfit.export import openpbr
from helpers import require_module
from export_cases import make_fit

mx = require_module("MaterialX", "pip install -e '.[dev]' (README install command)")

CASES = ["aniso-swapped", "conductor", "plastic", "plastic-coloured-f0"]


@pytest.mark.parametrize("label", CASES)
def test_validates_and_inverts(tmp_path, label):
    fit = make_fit(label)
    result = microfit.export(fit, "openpbr", tmp_path / "m.mtlx")
    doc = mx.createDocument()
    mx.readFromXmlFile(doc, str(result.files[0]))
    ok, message = openpbr.validate(doc)
    assert ok, message
    values = openpbr.read(result.files[0])
    p = fit.params
    if fit.model.anisotropic:
        ax, ay = roughness.openpbr_to_alpha(values["specular_roughness"],
                                            values["specular_roughness_anisotropy"])
        long_, short = max(p["alpha_x"], p["alpha_y"]), min(p["alpha_x"], p["alpha_y"])
        np.testing.assert_allclose([ax, ay], [long_, short], rtol=1e-9)
        turn = 0.0 if p["alpha_x"] >= p["alpha_y"] else math.pi / 2
        assert abs(math.remainder(values["rotation"] - p["rotation"] - turn, math.pi)) < 1e-9
    else:
        np.testing.assert_allclose(values["specular_roughness"] ** 2, p["alpha"], rtol=1e-9)
    if fit.model.diffuse:
        f0 = microfit.fresnel.f0_from_ior(values["specular_ior"]) * np.asarray(
            values["specular_color"])
        want = (microfit.fresnel.f0_from_ior(np.asarray(p["eta"]))
                if fit.model.fresnel == "dielectric" else p["f0"])
        np.testing.assert_allclose(f0, want, rtol=1e-9)
        np.testing.assert_allclose(values["base_color"], p["diffuse_albedo"], rtol=1e-9)
    elif fit.model.fresnel == "conductor":
        f0 = microfit.fresnel.f0_from_conductor(np.asarray(p["eta"]), np.asarray(p["k"]))
        np.testing.assert_allclose(values["base_color"], f0, rtol=1e-9)
        assert all(0 < c <= 1 for c in values["specular_color"])  # F82 edge tint
    else:
        np.testing.assert_allclose(values["base_color"], p["f0"], rtol=1e-9)
        assert values["specular_color"] == [1.0, 1.0, 1.0]  # Schlick is F82-tint, tint 1


def test_beckmann_refused(tmp_path):
    with pytest.raises(openpbr.UnsupportedExport, match="--refit"):
        microfit.export(make_fit("beckmann"), "openpbr", tmp_path / "b.mtlx")
