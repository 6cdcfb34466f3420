"""Blender export: the script runs in ``bpy`` (pip wheel in its own venv ``.tools/bpy``: bpy
needs numpy < 2, microfit's venv has numpy 2; the test process's one Blender process,
:func:`blender_scene.run_in_bpy`) and the node inputs read back equal."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import microfit
from microfit import roughness
from microfit.export import blender
from blender_scene import run_in_bpy
from export_cases import make_fit
from testtools import tool

ROOT = Path(__file__).resolve().parents[2]
BPY_PYTHON = ROOT / ".tools" / "bpy" / "bin" / "python"
READBACK = """
import json, runpy, sys
ns = runpy.run_path(sys.argv[1])
material = ns["build"]()
bsdf = next(n for n in material.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
out = {"distribution": bsdf.distribution,
       "tangent_linked": bsdf.inputs["Tangent"].is_linked}
for name in ns["VALUES"]:
    v = bsdf.inputs[name].default_value
    out[name] = list(v)[:3] if hasattr(v, "__len__") else float(v)
print("READBACK " + json.dumps(out))
"""

CASES = ["aniso-swapped", "plastic-coloured-f0", "multiscatter"]


@pytest.fixture(scope="module")
def bpy_python():
    return tool("bpy", BPY_PYTHON)


@pytest.mark.parametrize("label", CASES)
def test_script_runs_in_bpy_and_reads_back(tmp_path, bpy_python, label):
    fit = make_fit(label)
    result = microfit.export(fit, "blender", tmp_path / "m.py")
    readback = tmp_path / "readback.py"
    readback.write_text(READBACK)
    run = run_in_bpy(bpy_python, readback, [result.files[0]], tmp_path, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    line = next(x for x in run.stdout.splitlines() if x.startswith("READBACK "))
    got = json.loads(line[len("READBACK "):])
    for socket, key in blender.INPUTS.items():
        if key in result.values:
            # Blender stores float32.
            np.testing.assert_allclose(got[socket], result.values[key], rtol=2e-7, atol=1e-7)
    assert got["distribution"] == ("MULTI_GGX" if fit.model.multiscatter else "GGX")
    assert got["tangent_linked"] == fit.model.anisotropic


def test_conventions_invert_to_the_fit(tmp_path):
    fit = make_fit("aniso-swapped")  # alpha_y > alpha_x: swapped, a quarter turn added
    values = microfit.export(fit, "blender", tmp_path / "a.py").values
    ax, ay = roughness.disney_to_alpha(values["roughness"], values["anisotropic"])
    np.testing.assert_allclose([ax, ay], [fit.params["alpha_y"], fit.params["alpha_x"]],
                               rtol=1e-9)
    turn = 2 * math.pi * values["anisotropic_rotation"]
    assert abs(math.remainder(turn - fit.params["rotation"] - math.pi / 2, math.pi)) < 1e-9
