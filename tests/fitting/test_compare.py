"""microfit.compare / ``microfit compare``: the variant that generated a table ranks first.

The full check (8 generating variants x 20 seeds, confusion table) is
``benchmarks/bench_compare.py``; here three generating variants, one seed each, against the
nested rival that a criterion without a penalty would prefer (three model configurations in
all, so the test compiles little).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import microfit
from data_synth.generate import synthesize
from microfit import MeasurementTable, Model
from microfit.cli import main
from microfit.comparison import parse_variant, variant_name


def _table(params, seed):
    tb = synthesize(params=params, geometry="random", samples=1000,
                    noise="lognormal:sigma=0.02", seed=seed)
    return MeasurementTable.from_arrays(tb.wi, tb.wo, tb.values)


@pytest.fixture(scope="module")
def brushed():
    return _table(dict(ndf="ggx", anisotropic=True, alpha_x=0.3, alpha_y=0.1, rotation_deg=30.0,
                       f0=[0.9, 0.6, 0.3]), seed=5)


def test_variant_names_round_trip():
    for model in (Model(), Model(ndf="beckmann", anisotropic=True, diffuse=True),
                  Model(fresnel="conductor")):
        assert parse_variant(variant_name(model)) == model
    with pytest.raises(ValueError, match="NDF\\[-aniso\\]"):
        parse_variant("phong")


def test_anisotropic_table_ranks_its_generator_first(brushed):
    cmp = microfit.compare(brushed, ["ggx", "ggx-aniso"])
    assert [r.name for r in cmp.ranking] == ["ggx-aniso", "ggx"]
    assert cmp.ranking[0].delta_bic == 0 and cmp.ranking[1].delta_bic > 10
    # The criteria are consistent with the statistics they come from.
    for r in cmp.ranking:
        s = r.statistics
        assert r.bic - r.aic == pytest.approx(s.n_free * (math.log(s.n) - 2))
    assert "ggx-aniso is preferred" in cmp.verdict() and "very strong" in cmp.verdict()
    doc = cmp.to_dict()
    assert doc["ranking"][0]["model"] == {
        "ndf": "ggx", "anisotropic": True, "masking": "smith-correlated", "fresnel": "schlick",
        "diffuse": False, "multiscatter": False, "roughness_convention": "squared"}
    assert doc["ranking"][0]["fit"]["schema"] == "microfit.fit/1"


def test_a_diffuse_lobe_is_found_and_an_absent_one_is_not():
    metal = dict(ndf="ggx", alpha=0.2, f0=[0.9, 0.6, 0.3])
    plastic = _table(dict(metal, diffuse=True, diffuse_albedo=[0.2, 0.1, 0.05]), seed=6)
    assert microfit.compare(plastic, ["ggx", "ggx+diffuse"]).best.name == "ggx+diffuse"
    # The extra lobe fits a metal no better: BIC's penalty keeps it second.
    cmp = microfit.compare(_table(metal, seed=7), ["ggx", "ggx+diffuse"])
    assert cmp.best.name == "ggx" and cmp.ranking[1].delta_bic > 0


def test_cli_writes_the_ranking_and_refuses_bad_variants(brushed, tmp_path, capsys,
                                                          monkeypatch):
    from microfit.cli import compare as cli_compare

    # Not the persistent compilation cache: that would change this process's JAX config.
    monkeypatch.setattr(cli_compare, "enable_compilation_cache", lambda: None)
    path = tmp_path / "brushed.csv"
    rows = ["theta_i,phi_i,theta_o,phi_o,r,g,b"]
    th_i, ph_i = np.arccos(brushed.wi[:, 2]), np.arctan2(brushed.wi[:, 1], brushed.wi[:, 0])
    th_o, ph_o = np.arccos(brushed.wo[:, 2]), np.arctan2(brushed.wo[:, 1], brushed.wo[:, 0])
    for k in range(brushed.n_samples):
        rows.append(",".join(f"{v:.17g}" for v in (th_i[k], ph_i[k], th_o[k], ph_o[k],
                                                     *brushed.values[k])))
    path.write_text("# units: rad\n" + "\n".join(rows) + "\n")
    out = tmp_path / "compare.json"
    code = main(["compare", str(path), "--models", "ggx,ggx-aniso", "-o", str(out)])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    doc = json.loads(out.read_text())
    assert [v["name"] for v in doc["ranking"]] == ["ggx-aniso", "ggx"]
    assert doc["ranking"][1]["delta_bic"] > 10 and {"bic", "aic", "fit"} <= set(doc["ranking"][0])
    assert "ggx-aniso is preferred" in printed.out and "dBIC" in printed.out
    before = out.read_bytes()
    code = main(["compare", str(path), "--models", "phong", "-o", str(out), "-f"])
    err = capsys.readouterr().err
    assert code == 2 and out.read_bytes() == before
    assert err.count("\n") == 1 and "unknown model variant 'phong'" in err
