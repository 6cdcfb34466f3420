"""data_synth writers and the ``data-synth`` command: schema, determinism, sidecar, MERL, CLI."""

import hashlib
import json
import subprocess
import sys
import warnings
from pathlib import Path

import jsonschema  # a dev extra (pip install -e ".[dev]"): missing, these tests must fail
import numpy as np
import pytest

import data_synth
from data_synth import cli
from data_synth.generate import generate, synthesize

REPO = Path(__file__).resolve().parents[2]


def _validate(sidecar):
    jsonschema.validate(sidecar, data_synth.sidecar_schema(),
                        cls=jsonschema.Draft202012Validator)


def _read(path, **kw):
    from microfit.data import MeasurementTable

    return MeasurementTable.read_csv(path, **kw)


def test_the_sidecar_schema_is_a_valid_json_schema():
    jsonschema.Draft202012Validator.check_schema(data_synth.sidecar_schema())


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(material="gold", geometry="goniometer", samples=300, noise="lognormal:sigma=0.05"),
        dict(material="copper", params={"fresnel": "conductor"}, geometry="specular",
             samples=300, noise="poisson:exposure=1e3+outliers:fraction=0.05"),
        dict(material="brushed-aluminium", geometry="merl", samples=3000,
             geometry_options={"anisotropic": True}, noise="grazing:sigma=0.02"),
        dict(material="smooth-plastic", geometry="in-plane", samples=200, directions="vectors",
             noise="gaussian:sigma=1e-3+missing:fraction=0.1"),
        dict(params={"ndf": "beckmann", "alpha": 0.3, "f0": 0.5}, geometry="random",
             samples=200, units="rad", quantity="brdf_cos"),
    ],
)
def test_written_tables_read_back_and_their_sidecars_validate(tmp_path, kwargs):
    out = tmp_path / "t.csv"
    sidecar = generate(output=out, seed=4, **kwargs)
    _validate(sidecar)
    on_disk = json.loads((tmp_path / "t.truth.json").read_text())
    assert on_disk == sidecar
    data = out.read_bytes()
    assert hashlib.sha256(data).hexdigest() == sidecar["table"]["sha256"]
    header = [l for l in data.decode().splitlines() if not l.startswith("#")][0].split(",")
    assert header == sidecar["table"]["columns"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        table = _read(out, drop_invalid=True)
    assert table.n_samples + table.n_dropped == sidecar["table"]["n_rows"]
    assert table.n_dropped == sidecar["table"]["n_invalid"]
    assert (table.sigma is not None) == sidecar["table"]["has_sigma"]
    t = sidecar["truth"]
    assert t["params"].get("alpha", t["params"].get("alpha_x")) > 0
    import microfit

    assert sidecar["seed"] == 4 and sidecar["generator"]["version"] == microfit.__version__


@pytest.mark.parametrize("directions, units", [("angles", "deg"), ("angles", "rad"),
                                               ("vectors", "deg")])
def test_noise_free_table_is_the_model_on_its_own_rows(tmp_path, directions, units):
    import jax

    out = tmp_path / "clean.csv"
    generate("brushed-aluminium", output=out, geometry="random", samples=400, seed=1,
             directions=directions, units=units)
    table = _read(out)
    truth = data_synth.resolve_truth("brushed-aluminium")
    with jax.enable_x64(True):
        ref = np.asarray(truth.model.eval(truth.params, table.wi, table.wo))
    np.testing.assert_allclose(table.values, ref, rtol=2e-8)
    assert table.sigma is None


def test_directions_are_rounded_before_the_truth_is_evaluated():
    t = synthesize("gold", geometry="random", samples=50, seed=2)
    np.testing.assert_array_equal(t.true_values, t.truth.eval(t.wi, t.wo))
    assert np.abs(t.wi - t.geometry.wi).max() < 1e-7


def test_brdf_cos_tables_read_back_as_brdf(tmp_path):
    kw = dict(geometry="random", samples=400, seed=3,
              noise="lognormal:sigma=0.1+missing:fraction=0.1,mark=negative")
    a = synthesize("rough-plastic", **kw)
    generate("rough-plastic", output=tmp_path / "c.csv", quantity="brdf_cos", **kw)
    text = (tmp_path / "c.csv").read_text()
    assert "# quantity: brdf_cos" in text
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        table = _read(tmp_path / "c.csv", drop_invalid=True)
    ok = ~a.noise_result.invalid
    assert table.n_dropped == int((~ok).sum()) > 0
    np.testing.assert_allclose(table.values, a.values[ok], rtol=1e-7)
    np.testing.assert_allclose(table.sigma, a.sigma[ok], rtol=1e-5)


def test_same_seed_same_bytes_and_another_seed_differs(tmp_path):
    kw = dict(geometry="specular", samples=500, noise="lognormal:sigma=0.05+outliers:fraction=0.02")
    runs = {}
    for run, seed in (("a", 8), ("b", 8), ("c", 9)):
        (tmp_path / run).mkdir()
        generate("silver", output=tmp_path / run / "t.csv", seed=seed, **kw)
        runs[run] = [(tmp_path / run / f).read_bytes() for f in ("t.csv", "t.truth.json")]
    assert runs["a"] == runs["b"]
    assert runs["a"][0] != runs["c"][0]


def test_existing_outputs_are_kept_unless_forced(tmp_path):
    out = tmp_path / "g.csv"
    generate("gold", output=out, samples=100, seed=1)
    before = out.read_bytes()
    with pytest.raises(FileExistsError, match="--force"):
        generate("gold", output=out, samples=100, seed=2)
    assert out.read_bytes() == before
    # The sidecar alone existing also blocks (both are checked before either is written).
    (tmp_path / "h.truth.json").write_text("{}")
    with pytest.raises(FileExistsError):
        generate("gold", output=tmp_path / "h.csv", samples=100, seed=2)
    assert not (tmp_path / "h.csv").exists()
    generate("gold", output=out, samples=100, seed=2, force=True)
    assert out.read_bytes() != before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.csv", "g.truth.json", "h.truth.json"]


def test_merl_binary_round_trips_through_microfit(tmp_path):
    from microfit.io.merl import merl_cell_directions, read_merl

    out = tmp_path / "cu.binary"
    sidecar = generate("copper", output=out, seed=5)
    _validate(sidecar)
    assert hashlib.sha256(out.read_bytes()).hexdigest() == sidecar["table"]["sha256"]
    rgb = read_merl(out)
    assert rgb.shape == (3, 90, 90, 180)
    wi, wo = (w.reshape(-1, 3) for w in merl_cell_directions())
    valid = (wi[:, 2] > 0) & (wo[:, 2] > 0)
    flat = rgb.reshape(3, -1).T
    assert np.isnan(flat[~valid]).all() and np.isfinite(flat[valid]).all()
    assert sidecar["table"]["n_rows"] == 1_458_000
    assert sidecar["geometry"]["n_samples"] == int(valid.sum())
    # write -> read is exact where float64 allows, so the file holds the truth at the cells
    # to the last bits.
    truth = data_synth.resolve_truth("copper")
    idx = np.flatnonzero(valid)[::97]
    np.testing.assert_allclose(flat[idx], truth.eval(wi[idx], wo[idx]), rtol=1e-15)
    with pytest.raises(ValueError, match="isotropic"):
        generate("brushed-aluminium", output=tmp_path / "ba.binary")


# ------------------------------------------------------------------------------ the command
def test_help_lists_presets_geometries_and_noise_models(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    names = list(data_synth.PRESETS) + list(data_synth.GEOMETRIES) + list(data_synth.NOISE_MODELS)
    for name in names:
        assert name in text


def test_list_prints_presets_with_their_parameters(capsys):
    assert cli.main(["--list"]) == 0
    text = capsys.readouterr().out
    assert "alpha=0.09 F0=(1.000, 0.782, 0.343)" in text
    assert "alpha_x=0.36 alpha_y=0.0625 rotation=30deg" in text
    for name in data_synth.PRESETS:
        assert name in text
    assert "theta_i=" in text and "sampling=uniform" in text


def test_cli_writes_a_table(tmp_path, capsys):
    out = tmp_path / "x.csv"
    rc = cli.main(["--material", "gold", "--params", "roughness=0.4", "--geometry", "random",
                   "-G", "sampling=cosine", "--samples", "150", "--noise",
                   "lognormal:sigma=0.05", "--seed", "3", "--min-elevation", "5", "-o", str(out)])
    assert rc == 0
    assert "wrote" in capsys.readouterr().out
    side = json.loads((tmp_path / "x.truth.json").read_text())
    assert side["truth"]["params"]["alpha"] == pytest.approx(0.16)
    assert side["geometry"]["params"] == {"sampling": "cosine", "min_elevation": 5.0}
    assert side["table"]["n_rows"] == 150


def test_cli_params_as_json_and_from_a_file(tmp_path):
    spec = {"ndf": "ggx", "anisotropic": True, "alpha_x": 0.3, "alpha_y": 0.1,
            "rotation_deg": 10, "f0": [0.9, 0.8, 0.7]}
    (tmp_path / "p.json").write_text(json.dumps(spec))
    for sub, params in (("a", json.dumps(spec)), ("b", f"@{tmp_path / 'p.json'}")):
        (tmp_path / sub).mkdir()
        assert cli.main(["--params", params, "-n", "100", "-g", "random",
                         "-o", str(tmp_path / sub / "t.csv")]) == 0
    assert (tmp_path / "a" / "t.csv").read_bytes() == (tmp_path / "b" / "t.csv").read_bytes()
    side = json.loads((tmp_path / "a" / "t.truth.json").read_text())
    assert side["truth"]["params"]["rotation"] == pytest.approx(np.radians(10))


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--material", "tin", "-o", "{}/a.csv"], "unknown material 'tin'"),
        (["--material", "gold", "-g", "moon", "-o", "{}/a.csv"], "unknown geometry 'moon'"),
        (["--material", "gold", "--noise", "lognormal:sigma=x", "-o", "{}/a.csv"],
         "must be a number"),
        (["--material", "gold", "-o", "{}/missing/a.csv"], "does not exist"),
        (["--material", "gold"], "missing -o"),
        (["--params", "alpha", "-o", "{}/a.csv"], "not key=value"),
        (["--params", "{bad json", "-o", "{}/a.csv"], "JSON"),
        (["--material", "gold", "--samples", "0", "-o", "{}/a.csv"], "samples"),
        (["--material", "gold", "--seed", "-1", "-o", "{}/a.csv"], "seed"),
        (["--material", "gold", "--samples", "10", "-o", "{}/a.binary"], "MERL"),
        (["--material", "gold", "--bogus"], "unrecognized arguments"),
    ],
)
def test_bad_input_gives_one_line_and_status_2(tmp_path, capsys, argv, match):
    argv = [a.replace("{}", str(tmp_path)) for a in argv]
    try:
        rc = cli.main(argv)
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("data-synth: error:"), err
    assert match in err
    assert not (tmp_path / "a.csv").exists()


def test_console_script_reports_errors_without_traceback(tmp_path):
    exe = Path(sys.executable).with_name("data-synth")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "data_synth.cli"]
    out = subprocess.run(cmd + ["--material", "gold", "--params", "alpha=-1",
                                "-o", str(tmp_path / "a.csv")],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr and out.stderr.count("\n") == 1
    assert "alpha" in out.stderr


def test_example_data_regenerates_byte_for_byte(tmp_path, capsys):
    """The script's ``main`` in this process (a process of its own would add a JAX import;
    the console script's exit path is checked above)."""
    import runpy

    script = REPO / "examples" / "make_example_data.py"
    runpy.run_path(str(script), run_name="make_example_data")["main"](["--out", str(tmp_path)])
    assert capsys.readouterr().out.count(" rows, sha256 ") == 3
    shipped = sorted((REPO / "examples" / "data").glob("*"))
    made = sorted(tmp_path.glob("*"))
    assert [p.name for p in made] == [p.name for p in shipped]
    for a, b in zip(shipped, made):
        assert a.read_bytes() == b.read_bytes(), a.name
    assert sum(p.stat().st_size for p in shipped) <= 1_000_000
    for p in shipped:
        if p.name.endswith(".truth.json"):
            _validate(json.loads(p.read_text()))
