"""The file guard's corpus (issue 21): hostile paths and options against every command.

Classes (the issue's numbering): 1 inputs destroyed, 5 values that break a renderer file
(the ``$`` of a Mitsuba name), 6 tracebacks/hangs/wrong exit codes, 7 terminal escapes; plus
the writer's own promises (a set of outputs all or none, a folder swapped in whole).

Every refusal must: exit 2, print one line on stderr and nothing on stdout, hold no raw
control character, and leave the folder exactly as it was. The registry walk runs the common
promises against every command of ``microfit.cli.COMMANDS``; a command that does not declare
its files to the guard (``file_plan(args)``) or has no case here fails it.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import shutil
from pathlib import Path

import pytest

from tests.helpers import cli_in_process

ROOT = Path(__file__).resolve().parents[2]
FIT_ISO = ROOT / "tests" / "data" / "fit_json" / "valid_iso.json"
FIT_ANISO = ROOT / "tests" / "data" / "fit_json" / "valid_aniso.json"
TABLE = ROOT / "examples" / "data" / "gold_goniometer.csv"
ESC = "\x1b[31m"


def snapshot(root):
    """Names, kinds, sizes, contents and link targets of everything under ``root``."""
    out = {}
    for dirpath, dirs, files in os.walk(root):
        for name in dirs + files:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = ("link", os.readlink(p))
            elif p.is_fifo():
                out[rel] = ("fifo",)
            elif p.is_dir():
                out[rel] = ("dir",)
            else:
                out[rel] = ("file", hashlib.sha256(p.read_bytes()).hexdigest())
    return out


def refused(proc, fragment=None):
    """The promises of a refusal (the caller checks the folder)."""
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert proc.stdout == ""
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert not any(ord(c) < 32 or ord(c) == 127 for c in lines[0]), lines[0]
    if fragment is not None:
        assert fragment in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """A case folder: fits, a table, a FIFO, links; copied fresh per test by ``case``."""
    root = tmp_path_factory.mktemp("guard")
    shutil.copy(FIT_ISO, root / "iso.json")
    shutil.copy(FIT_ANISO, root / "brushed.json")
    shutil.copy(TABLE, root / "t.csv")
    from data_synth.capture import write_capture

    write_capture(root / "capture", 2, noise="", seed=0)  # 2 x 2 texels: the fit-maps input
    return root


@pytest.fixture
def case(folder, tmp_path, monkeypatch):
    """A fresh copy of the case folder as the current directory, with a FIFO and links."""
    work = tmp_path / "case"
    shutil.copytree(folder, work)
    os.mkfifo(work / "fifo")
    os.symlink("iso.json", work / "isolink.gltf")
    os.link(work / "iso.json", work / "hard.gltf")
    (work / "sub").mkdir()
    monkeypatch.chdir(work)
    return work


def run_refused(argv, capsys, work, fragment=None):
    before = snapshot(work)
    line = refused(cli_in_process(argv, capsys), fragment)
    assert snapshot(work) == before
    return line


# ------------------------------------------------------------------ class 1: inputs destroyed
@pytest.mark.parametrize("to", ["gltf", "openpbr", "mitsuba", "blender"])
def test_export_output_is_the_input_fit(case, capsys, to):
    run_refused(["export", "iso.json", "--to", to, "-o", "iso.json", "-f"], capsys, case,
                "is the input iso.json")


@pytest.mark.parametrize("out", ["isolink.gltf", "hard.gltf", "sub/../iso.json"])
def test_export_output_is_the_input_by_another_name(case, capsys, out):
    """A symlink, a hard link and a ``..`` path to the input fit, with --force."""
    run_refused(["export", "iso.json", "--to", "gltf", "-o", out, "-f"], capsys, case,
                "refusing to overwrite")


def test_export_refit_table_is_the_output(case, capsys):
    run_refused(["export", "iso.json", "--to", "gltf", "--refit", "t.csv", "-o", "t.csv",
                 "-f"], capsys, case, "is the input --refit t.csv")


def test_export_sidecar_is_the_input(case, capsys):
    """The uncertainty sidecar of ``-o x.gltf`` is ``x.gltf.uncertainty.json``: if that is
    the fit, refused (a sidecar is a declared output like any other)."""
    shutil.copy(case / "iso.json", case / "x.gltf.uncertainty.json")
    run_refused(["export", "x.gltf.uncertainty.json", "--to", "gltf", "-o", "x.gltf", "-f"],
                capsys, case, "is the input x.gltf.uncertainty.json")


def test_export_mitsuba_readme_example_keeps_the_fit(case, capsys):
    """``microfit export brushed.json --to mitsuba -o brushed.xml`` (the README's example):
    the scene dict no longer goes to ``brushed.json`` (the name clash does not depend on the
    model; an isotropic fit keeps the test to one compilation). The fit is unchanged."""
    shutil.copy(case / "iso.json", case / "gold.json")
    fit_bytes = (case / "gold.json").read_bytes()
    proc = cli_in_process(["export", "gold.json", "--to", "mitsuba", "-o", "gold.xml"],
                          capsys)
    assert proc.returncode == 0, proc.stderr
    assert (case / "gold.json").read_bytes() == fit_bytes
    assert {"gold.xml", "gold.mitsuba.json", "gold.xml.uncertainty.json"} <= set(
        os.listdir(case))
    assert json.loads((case / "gold.mitsuba.json").read_text())["shape"]
    # Class 7: the "wrote" lines escape the names (the same programs: no new compilation).
    proc = cli_in_process(["export", "gold.json", "--to", "mitsuba", "-o", f"x{ESC}.xml"],
                          capsys)
    assert proc.returncode == 0, proc.stderr
    assert "\x1b" not in proc.stdout and "x\\x1b[31m.xml" in proc.stdout


def test_export_mitsuba_dict_name_is_the_input(case, capsys):
    shutil.copy(case / "brushed.json", case / "m.mitsuba.json")
    run_refused(["export", "m.mitsuba.json", "--to", "mitsuba", "-o", "m.xml", "-f"], capsys,
                case, "is the input m.mitsuba.json")


@pytest.mark.parametrize("option", ["--env", "--data", "fit"])
def test_preview_output_is_an_input(case, capsys, option):
    shutil.copy(case / "iso.json", case / "in.png")
    argv = ["preview", "in.png" if option == "fit" else "iso.json", "-o", "in.png", "-f"]
    if option != "fit":
        argv += [option, "in.png"]
    run_refused(argv, capsys, case, "is the input")


def test_compare_output_is_the_table(case, capsys):
    shutil.copy(case / "t.csv", case / "t.json")
    run_refused(["compare", "t.json", "-o", "t.json", "-f"], capsys, case, "is the input")


def test_data_synth_params_file_is_the_output(case, capsys):
    from data_synth.cli import main

    (case / "p.csv").write_text("{}")
    before = snapshot(case)
    status = main(["--material", "gold", "-p", "@p.csv", "-o", "p.csv", "-f"])
    out, err = capsys.readouterr()
    assert status == 2 and out == "" and "is the input --params p.csv" in err
    assert snapshot(case) == before


# ---------------------------------------------- class 5: Mitsuba's own '$' substitution
def test_mitsuba_dollar_name_refused(case, capsys):
    run_refused(["export", "brushed.json", "--to", "mitsuba", "-o", "a$b.xml"], capsys, case,
                "'$'")


# ---------------------------------- class 6: one line and exit 2, never a hang or traceback
def test_export_to_fifo(case, capsys):
    run_refused(["export", "iso.json", "--to", "gltf", "-o", "fifo", "-f"], capsys, case,
                "FIFO")


def test_export_from_fifo(case, capsys):
    run_refused(["export", "fifo", "--to", "gltf", "-o", "x.gltf"], capsys, case, "FIFO")


def test_preview_env_fifo_does_not_hang(case, capsys):
    run_refused(["preview", "iso.json", "-o", "p.png", "--env", "fifo"], capsys, case,
                "--env fifo: is a FIFO")


@pytest.mark.parametrize("option,value", [("--size", "0"), ("--size", "100000000"),
                                          ("--samples", "-1"), ("--env-radiance", "nan"),
                                          ("--env-radiance", "inf"),
                                          ("--env-radiance", "-1")])
def test_preview_bad_numbers(case, capsys, option, value):
    run_refused(["preview", "iso.json", "-o", "p.png", option, value], capsys, case, option)


@pytest.mark.parametrize("argv", [["capture", "--size", "100000000", "-o", "cap"],
                                  ["capture", "--size", "0", "-o", "cap"],
                                  ["capture", "--size", "4", "-o", "fifo"],
                                  ["capture", "--size", "4", "-o", "t.csv"],
                                  ["--material", "gold", "--samples", "100000000000",
                                   "-o", "g.csv"],
                                  ["--material", "gold", "-p", "@fifo", "-o", "g.csv"],
                                  ["--material", "gold", "-o", "fifo", "-f"]])
def test_data_synth_refusals(case, capsys, argv):
    from data_synth.cli import main

    before = snapshot(case)
    try:
        status = main(argv)
    except SystemExit as exc:
        status = exc.code
    out, err = capsys.readouterr()
    assert status == 2 and out == "" and len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    assert snapshot(case) == before


@pytest.mark.parametrize("existing", ["x.gltf.uncertainty.json"])
def test_export_refuses_before_writing_any_file(case, capsys, existing):
    """An existing sidecar (not the material) refuses the export with nothing written."""
    (case / existing).write_text("keep")
    run_refused(["export", "iso.json", "--to", "gltf", "-o", "x.gltf"], capsys, case,
                "already exists")


def test_export_mitsuba_refuses_before_writing_any_file(case, capsys):
    (case / "m.obj").write_text("keep")
    run_refused(["export", "brushed.json", "--to", "mitsuba", "-o", "m.xml"], capsys, case,
                "m.obj: already exists")


@pytest.mark.parametrize("command", ["export", "preview"])
def test_null_parameter_value_refused_at_read(case, capsys, command):
    """Class 5: a fit JSON with a ``null`` value (a non-finite number when written) never
    reaches a renderer file or a shaded sphere; the message names the JSON path."""
    doc = json.loads((case / "iso.json").read_text())
    doc["parameters"]["f0"]["value"][1] = None
    (case / "null.json").write_text(json.dumps(doc))
    argv = (["export", "null.json", "--to", "gltf", "-o", "n.gltf"] if command == "export"
            else ["preview", "null.json", "-o", "n.png"])
    run_refused(argv, capsys, case, "parameters.f0.value[1]: null is not a number")


def _maps_folder(root, manifest):
    folder = root / "maps"
    folder.mkdir()
    (folder / "maps.json").write_text(manifest)
    return folder


@pytest.mark.parametrize("manifest,fragment", [
    ("[" * 100000 + "]" * 100000, "nested deeper"),
    ('{"format": "microfit.maps/1", "complete": true, "width": null}', "width: null is not"),
    ('{"format": "microfit.maps/1", "complete": true, "width": 4, "height": 4, '
     '"channels": ["R"], "model": {"ndf": "ggx", "masking": "m", "fresnel": "schlick", '
     '"anisotropic": "up"}}',
     "model.anisotropic"),
    ('{"format": "microfit.maps/1", "complete": true, "width": 4, "height": 4, '
     '"channels": ["R"], "model": {"ndf": "ggx", "anisotropic": false, "masking": "m", '
     '"fresnel": "schlick", "diffuse": false, "multiscatter": false}, '
     '"files": {"alpha": {"file": "../../etc/passwd", "channels": ["Y"]}}}',
     "not a file name inside"),
    ('{"format": "microfit.maps/1", "complete": true, "width": 1e999}', "width: number too large"),
])
def test_export_bad_maps_json(case, capsys, manifest, fragment):
    _maps_folder(case, manifest)
    run_refused(["export", "maps", "--to", "gltf", "-o", "m.glb"], capsys, case, fragment)


# ---------------------------------------------------------------- class 7: terminal escapes
def test_data_synth_lines_escaped(case, capsys):
    from data_synth.cli import main

    (case / f"g{ESC}.csv").write_text("keep")
    assert main(["--material", "gold", "-o", f"g{ESC}.csv"]) == 2
    out, err = capsys.readouterr()
    assert "\x1b" not in err and "g\\x1b[31m.csv" in err
    from data_synth.capture import main as capture_main

    assert capture_main(["--size", "2", "--noise", "", "-o", f"c{ESC}"]) == 0
    out, err = capsys.readouterr()
    assert "\x1b" not in out and "c\\x1b[31m" in out


# ------------------------------------------------------- the registry: every command, guarded
def _argv(name, inp, out, force):
    """An invocation of command ``name`` reading ``inp`` and writing ``out``."""
    f = ["-f"] if force else []
    return {
        "fit": ["fit", inp, "-o", out, *f],
        "compare": ["compare", inp, "-o", out, *f],
        "export": ["export", inp, "--to", "gltf", "-o", out, *f],
        "preview": ["preview", inp, "-o", out, *f],
        "fit-maps": ["fit-maps", inp, "--out-dir", out, *f],
        "view": ["view", inp, "-o", out, *f],
    }[name]


#: Per command: (input file, an output name) in the case folder; None: the command reads and
#: writes no file (its ``file_plan`` must declare none).
REGISTRY_CASES = {
    "fit": ("t.csv", "out.json"),
    "compare": ("t.csv", "out.json"),
    "export": ("iso.json", "out.gltf"),
    "preview": ("in.png", "out.png"),
    "fit-maps": ("capture/capture.json", "outdir"),
    "view": ("iso.json", "out.html"),
    "warmup": None,
    "serve": None,
}


@pytest.fixture
def registry_case(case):
    shutil.copy(case / "iso.json", case / "in.png")
    return case


def test_registry_every_command_declares_its_files():
    from microfit import cli

    for name, module in cli.COMMANDS.items():
        assert callable(getattr(importlib.import_module(module), "file_plan", None)), (
            f"command {name} ({module}) declares no file_plan(args) to the guard")
        assert name in REGISTRY_CASES, f"command {name} has no case in the guard's corpus"


@pytest.mark.parametrize("name", sorted(REGISTRY_CASES))
def test_registry_common_promises(registry_case, capsys, name):
    from microfit import cli

    assert name in cli.COMMANDS
    work = registry_case
    module = importlib.import_module(cli.COMMANDS[name])
    if REGISTRY_CASES[name] is None:
        args = cli.build_parser().parse_args([name])
        plan = module.file_plan(args)
        assert plan.inputs == () and plan.outputs == ()
        return
    inp, out = REGISTRY_CASES[name]
    # The plan declares the input and the output.
    plan = module.file_plan(cli.build_parser().parse_args(_argv(name, inp, out, False)))
    assert Path(inp).resolve() in {Path(i.path).resolve() for i in plan.inputs}
    assert Path(out).resolve() in {o.target for o in plan.outputs}
    # The output is the input: refused with and without --force.
    for force in (False, True):
        run_refused(_argv(name, inp, inp, force), capsys, work)
    # An existing output without --force; a FIFO output with and without it.
    existing = f"old{ESC}" + Path(out).suffix
    if name == "fit-maps":
        (work / existing).mkdir()
        (work / existing / "maps.json").write_text("{}")
    else:
        (work / existing).write_text("keep")
    line = run_refused(_argv(name, inp, existing, False), capsys, work)
    assert "old\\x1b[31m" in line  # the path shown escaped
    for force in (False, True):
        run_refused(_argv(name, inp, "fifo", force), capsys, work)
    # An input that is a FIFO is refused without being opened.
    run_refused(_argv(name, "fifo", out, False), capsys, work, "FIFO")


def test_fit_maps_out_dir_holding_the_capture(registry_case, capsys):
    """Class 1: ``--out-dir`` equal to the capture's folder would let a map replace an input
    image named like it: refused with or without --force."""
    for force in ([], ["-f"]):
        run_refused(["fit-maps", "capture/capture.json", "--out-dir", "capture", *force],
                    capsys, registry_case, "holds the input capture/capture.json")


# ------------------------------------------------------------- the writer: sets and folders
def test_atomic_set_all_or_none(tmp_path):
    from microfit.io.atomic import atomic_set, atomic_write

    with pytest.raises(RuntimeError):
        with atomic_set():
            atomic_write(tmp_path / "a", "a")
            raise RuntimeError("fails after the first file")
    assert os.listdir(tmp_path) == []
    with atomic_set():
        atomic_write(tmp_path / "a", "a")
        atomic_write(tmp_path / "b", "b")
        assert os.listdir(tmp_path) != [] and not (tmp_path / "a").exists()
    assert (tmp_path / "a").read_text() == "a" and (tmp_path / "b").read_text() == "b"
    assert sorted(os.listdir(tmp_path)) == ["a", "b"]


def test_atomic_set_rolls_back_when_a_commit_fails(tmp_path):
    """A file that appears between staging and commit (without force) refuses the set and
    puts back what the set already replaced."""
    from microfit.io.atomic import atomic_set, atomic_write

    (tmp_path / "a").write_text("old a")
    with pytest.raises(FileExistsError):
        with atomic_set():
            atomic_write(tmp_path / "a", "new a", force=True)
            atomic_write(tmp_path / "b", "new b")
            (tmp_path / "b").write_text("someone else's")
    assert (tmp_path / "a").read_text() == "old a"
    assert (tmp_path / "b").read_text() == "someone else's"
    assert sorted(os.listdir(tmp_path)) == ["a", "b"]


def test_atomic_set_refuses_undeclared_outputs(tmp_path):
    from microfit.io.atomic import UndeclaredOutputError, atomic_set, atomic_write

    with pytest.raises(UndeclaredOutputError):
        with atomic_set([tmp_path / "a"]):
            atomic_write(tmp_path / "a", "a")
            atomic_write(tmp_path / "b", "b")
    assert os.listdir(tmp_path) == []


def test_replace_directory_keeps_the_old_folder_on_failure(tmp_path):
    from microfit.io.guard import replace_directory

    out = tmp_path / "maps"
    out.mkdir()
    (out / "maps.json").write_text("finished")
    with pytest.raises(FileExistsError):
        with replace_directory(out):
            pass
    with pytest.raises(RuntimeError):
        with replace_directory(out, force=True) as fresh:
            (fresh / "maps.json").write_text("half")
            raise RuntimeError("the fit failed")
    assert (out / "maps.json").read_text() == "finished"
    assert os.listdir(tmp_path) == ["maps"]
    with replace_directory(out, force=True) as fresh:
        (fresh / "maps.json").write_text("new")
    assert (out / "maps.json").read_text() == "new" and os.listdir(tmp_path) == ["maps"]
