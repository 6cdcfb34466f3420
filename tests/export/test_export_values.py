"""Every value that reaches a renderer file is finite and inside the target's documented range,
or the export refuses with one line naming the parameter (exit 2 through the CLI) and writes
nothing (issue 21, item 5): a fit JSON with ``null`` values, a ``--diffuse --fix f0=0`` fit
(0/0 in the specular tint), maps with ``alpha = -0.5`` or ``F0 = 5``; a ``--refit`` that did
not converge is exported with a one-line warning on stderr."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from helpers import cli_in_process

import microfit
from microfit.export import TARGETS, UnsupportedExport, target_module
from microfit.export.base import ETA_MAX
from export_cases import CASES, make_fit

CASES.setdefault("diffuse-f0-zero", (dict(diffuse=True),
                                     dict(alpha=0.2, f0=[0.0, 0.0, 0.0],
                                          diffuse_albedo=[0.5, 0.4, 0.3])))

_NONFINITE = re.compile(r"\b(nan|NaN|inf|Infinity)\b")


#: A few fidelity directions (the default hemisphere grid costs seconds per export).
_FEW = tuple(__import__("microfit.export.fidelity", fromlist=["x"]).hemisphere_grid(2, 3)) + (None,)


def _written(tmp_path):
    return sorted(p.name for p in tmp_path.iterdir())


@pytest.mark.parametrize("to", ["openpbr", "blender"])  # where 0/0 reached the file
def test_diffuse_fit_with_f0_fixed_at_zero_exports_finite_values(tmp_path, to):
    out = tmp_path / f"d{target_module(to).SUFFIX}"
    result = microfit.export(make_fit("diffuse-f0-zero"), to, out, directions=_FEW)
    for name, value in result.values.items():
        assert np.all(np.isfinite(np.asarray(value))), (name, value)
    for path in result.files:
        assert not _NONFINITE.search(path.read_text()), path


@pytest.mark.parametrize("to", list(TARGETS))
def test_fit_json_with_null_value_is_refused_naming_it(tmp_path, capsys, to):
    src = tmp_path / "fit.json"
    make_fit("iso-schlick").to_json(src)
    doc = json.loads(src.read_text())
    doc["parameters"]["f0"]["value"][0] = None
    src.write_text(json.dumps(doc))
    proc = cli_in_process(["export", src, "--to", to, "-o", tmp_path / "out"], capsys)
    assert proc.returncode == 2, proc.stderr
    # Refused by the validated fit-JSON reader, before any value is converted.
    assert proc.stderr.count("\n") == 1 and "parameters.f0.value[0]: null" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert _written(tmp_path) == ["fit.json"]


@pytest.mark.parametrize("to", list(TARGETS))
def test_every_converted_value_is_inside_the_documented_range(to):
    # The conversion alone (what export() checks before writing), on every model option.
    import jax.numpy as jnp

    module = target_module(to)
    for label in CASES:
        fit = make_fit(label)
        try:
            plan = module.plan(fit)
        except UnsupportedExport:
            continue
        p = {k: jnp.asarray(v) for k, v in fit.params.items()}
        values = module.convert(fit.model, plan, p)
        for name, value in values.items():
            v = np.asarray(value)
            assert np.all(np.isfinite(v)), (label, name, v)
            rng = module.RANGES.get(name)
            if rng is not None:
                assert np.all((v >= rng.low) & (v <= rng.high)), (label, name, v)
        etas = [np.max(values[k]) for k in ("eta", "ior", "specular_ior") if k in values]
        assert all(e <= ETA_MAX for e in etas), (label, etas)


def test_out_of_range_value_names_the_parameter(tmp_path):
    # A hand-made result with F0 above 1 (no solver gives it): refused before writing.
    fit = make_fit("iso-schlick")
    fit.params["f0"] = np.array([1.4, 0.5, 0.2])
    with pytest.raises(UnsupportedExport, match=r"f0 = 1\.4 is outside \[0, 1\]"):
        microfit.export(fit, "gltf", tmp_path / "g.gltf", directions=_FEW)
    assert _written(tmp_path) == []


@pytest.mark.parametrize("name, value, fragment", [
    ("alpha", -0.5, "alpha = -0.5 at row 0, column 0 is outside [0.0001, 1]"),
    ("f0", 5.0, "f0 = 5 at row 0, column 0 is outside [0, 1]"),
])
def test_maps_out_of_range_exit_2_and_write_nothing(tmp_path, capsys, name, value, fragment):
    from maps_cases import make_maps, metal_params

    params = metal_params()
    params[name] = np.array(params[name])
    params[name][0, 0] = value
    folder = make_maps(tmp_path / "maps", microfit.Model(), params, 8, 8)
    proc = cli_in_process(["export", folder, "--to", "gltf", "-o", tmp_path / "m.glb"], capsys)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and fragment in proc.stderr, proc.stderr
    assert _written(tmp_path) == ["maps"]


def test_unconverged_refit_says_so_on_stderr(tmp_path, capsys, monkeypatch):
    # The refit is replaced by a result that did not converge (a real one would need a
    # hostile table and a long solve); the export goes on and says it in one line.
    src = tmp_path / "fit.json"
    make_fit("beckmann").to_json(src)
    table = tmp_path / "t.csv"
    table.write_text("theta_i,phi_i,theta_o,phi_o,r,g,b\n# unit: deg\n")

    def unconverged(data, model, fix=None):
        out = make_fit("iso-schlick")
        out.diagnostics.update(converged=False, message="max steps reached")
        return out

    monkeypatch.setattr(microfit, "fit", unconverged)
    monkeypatch.setattr(microfit.data.MeasurementTable, "read_csv",
                        classmethod(lambda cls, path: _fake_table()))
    proc = cli_in_process(["export", src, "--to", "gltf", "--refit", table,
                           "-o", tmp_path / "g.gltf", "--quiet"], capsys)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and "did not converge (max steps reached)" in lines[0], lines
    side = json.loads((tmp_path / "g.gltf.uncertainty.json").read_text())
    assert side["refit"]["converged"] is False


def _fake_table():
    from microfit.export.fidelity import hemisphere_grid

    wi, wo = hemisphere_grid(3, 4)
    fit = make_fit("iso-schlick")

    class Table:
        pass

    t = Table()
    t.wi, t.wo, t.values = wi, wo, np.asarray(fit.eval(wi, wo))
    return t


@pytest.mark.parametrize("to, fragment", [
    ("gltf", None), ("mitsuba", None),
    ("openpbr", "specular_color = 1.34444 is outside [0, 1]"),
    ("blender", "specular_tint = 1.34444 is outside [0, 1]"),
])
def test_dielectric_with_f0_near_one_never_gets_an_index_above_ten(to, fragment):
    # A diffuse fit with F0 = 0.9 (ior 37 before): glTF carries the F0 above that of ior 10
    # in specularColorFactor (no maximum in KHR_materials_specular), Mitsuba in (eta, k);
    # OpenPBR's and Blender's specular colours stop at 1: refused, naming the value.
    import jax.numpy as jnp

    from microfit.export.base import check_values

    CASES.setdefault("diffuse-high-f0", (dict(diffuse=True),
                                         dict(alpha=0.2, f0=[0.9, 0.8, 0.7],
                                              diffuse_albedo=[0.1, 0.1, 0.1])))
    module = target_module(to)
    fit = make_fit("diffuse-high-f0")
    values = module.convert(fit.model, module.plan(fit),
                            {k: jnp.asarray(v) for k, v in fit.params.items()})
    etas = [np.max(values[k]) for k in ("eta", "ior", "specular_ior") if k in values]
    assert all(e <= ETA_MAX for e in etas), etas
    if fragment is None:
        check_values(to, values, module.RANGES)
    else:
        with pytest.raises(UnsupportedExport, match=re.escape(fragment)):
            check_values(to, values, module.RANGES)


def test_dollar_in_a_mitsuba_name_is_refused_before_writing(tmp_path, capsys):
    # Mitsuba substitutes "$name" in scene files: the OBJ referenced by the XML would break.
    src = tmp_path / "fit.json"
    make_fit("aniso-schlick").to_json(src)
    proc = cli_in_process(["export", src, "--to", "mitsuba", "-o", tmp_path / "a$b.xml"],
                          capsys)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "'$'" in proc.stderr
    assert _written(tmp_path) == ["fit.json"]
