"""Names and places of what the commands write (issue 24): data-synth's truth beside its
table as ``X.truth.json`` (``X.json`` is the natural name of the fit), ``export`` beside its
input unless ``-o``, ``data.path`` in a fit JSON resolvable from the JSON's own folder,
``-q`` on export, ``data-synth --version``, fidelity fractions printed as percentages."""

import json
import os
from pathlib import Path

import pytest

from data_synth import cli as synth_cli
from microfit.cli import main
from export_cases import make_fit


def test_data_synth_truth_is_x_truth_json(tmp_path, capsys):
    out = tmp_path / "gold.csv"
    assert synth_cli.main(["--material", "gold", "--samples", "50", "-o", str(out)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gold.csv", "gold.truth.json"]
    assert json.loads((tmp_path / "gold.truth.json").read_text())["truth"]["name"] == "gold"
    assert "its truth " + str(tmp_path / "gold.truth.json") in capsys.readouterr().out


def test_data_synth_version(capsys):
    with pytest.raises(SystemExit) as exc:
        synth_cli.main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.startswith("data-synth ")


def test_export_writes_beside_its_input_quietly_and_in_percent(tmp_path, monkeypatch, capsys):
    folder = tmp_path / "fits"
    folder.mkdir()
    make_fit("iso-schlick").to_json(folder / "a.json")
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert main(["export", str(folder / "a.json"), "--to", "mitsuba", "-q"]) == 0
    assert capsys.readouterr() == ("", "")
    assert (folder / "a.xml").is_file() and list(elsewhere.iterdir()) == []
    assert main(["export", str(folder / "a.json"), "--to", "mitsuba", "-f"]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if "relative RMS" in x)
    assert line.split("relative RMS ")[1].split()[1] == "%", line


def test_fit_json_data_path_is_relative_to_the_json(tmp_path):
    from microfit.cli.fit import data_path_from

    data = tmp_path / "scans" / "gold.csv"
    for doc in (tmp_path / "out" / "deep" / "f.json", tmp_path / "f.json",
                Path(os.path.relpath(tmp_path / "x" / "f.json"))):
        rel = data_path_from(doc, data)
        assert not os.path.isabs(rel)
        assert (Path(doc).resolve().parent / rel).resolve() == data.resolve()
