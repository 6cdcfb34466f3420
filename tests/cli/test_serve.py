"""``microfit serve``: a served command is the in-process command, faster.

One server for the module (its own runtime folder, the suite's executable cache); every
served command runs as a user runs it, ``python -m microfit.cli`` in a subprocess, and is
compared with the same command run in-process (``microfit.cli.main(argv)`` in this test
process, which never asks a server; each extra interpreter would cost a JAX import) in a twin
folder (same relative names, so the outputs must be the same bytes). What a process of its
own says when it compiles is tests/cli/test_cli.py's (cold and warm fits). Tables are small
(240 rows, one row count: the programs compile once). A run the server answered is told
apart by the server's request count (asked in-process: ``serve --status``).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time
from contextlib import chdir
from pathlib import Path
from unittest import mock

import pytest
from helpers import cli_in_process

CMD = [sys.executable, "-m", "microfit.cli"]
ROWS = 240

#: Lines (and JSON fields) that hold a wall time or say where the programs came from (a warm
#: server holds them; a process loads them from the executable cache): the only bytes that
#: may differ.
TIME_LINE = re.compile(r"^\s*time\s+=.*$|^\d+\.\d+ s end to end.*$|\(\d+\.\d+ s end to end[^)]*\)"
                       r"|(?<=programs compiled in )\d+\.\d+ s", re.M)
TIME_KEYS = {"compile_time_s", "wall_time_s", "load_time_s", "fit_time_s", "end_to_end_s",
             "compiles", "executables_loaded", "wall_s_this_run",
             # what end_to_end_s counts from: a process's start, a call's "program start"
             # (the served run's own is checked: test_fit_served_is_the_in_process_fit)
             "end_to_end_from"}


def _table(path, seed, preset="gold"):
    from data_synth.generate import generate

    generate(preset, None, path, force=True, geometry="random", samples=ROWS,
             noise="lognormal:sigma=0.02", seed=seed)
    return path


def _env(runtime, **extra):
    env = dict(os.environ)
    env.pop("MICROFIT_SERVER", None)
    env["XDG_RUNTIME_DIR"] = str(runtime)
    env.update(extra)
    return env


def _run(args, env, cwd, **kwargs):
    return subprocess.run(CMD + [str(a) for a in args], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=600, **kwargs)


def _served_count(env, capsys):
    """The requests the server of ``env``'s runtime folder has served (``serve --status``,
    in-process), or None when none answers."""
    capsys.readouterr()
    with mock.patch.dict(os.environ, XDG_RUNTIME_DIR=env["XDG_RUNTIME_DIR"]):
        out = cli_in_process(["serve", "--status"], capsys)
    match = re.search(r"(\d+) requests served", out.stdout)
    return int(match.group(1)) if match else None


def _in_process(args, folder, capsys):
    """``args`` run by ``microfit.cli.main`` in this process with ``folder`` as the working
    folder (never served: a call from Python is not the process's own command line), under
    numpy's default print options: ``import colour`` (data_synth's, in this process) sets
    ``legacy="1.13"`` for the whole process, and ``view`` writes the fit's repr in its page."""
    import numpy as np

    capsys.readouterr()
    with chdir(folder), np.printoptions(legacy=False):
        return cli_in_process(args, capsys)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    runtime = tmp_path_factory.mktemp("runtime")
    os.chmod(runtime, 0o700)
    env = _env(runtime)
    started = _run(["serve", "--detach", "--idle-timeout", "600"], env, "/")
    assert started.returncode == 0, started.stderr
    assert "started" in started.stdout, started.stdout
    yield env
    _run(["serve", "--stop"], env, "/")


@pytest.fixture(scope="module")
def twins(tmp_path_factory):
    """Two folders with the same table under the same name: served in A, in-process in B."""
    a, b = tmp_path_factory.mktemp("served"), tmp_path_factory.mktemp("inproc")
    for folder in (a, b):
        _table(folder / "t.csv", seed=3)
    return a, b


def _strip_times(value):
    if isinstance(value, dict):
        return {k: _strip_times(v) for k, v in value.items() if k not in TIME_KEYS}
    if isinstance(value, list):
        return [_strip_times(v) for v in value]
    return value


def _both(args, server, twins, capsys, *, answered=True):
    """``args`` with the server in A, then in-process in B. ``answered``: whether the server
    runs it (else the client answers it alone: --help, --version, a usage error of a microfit
    subcommand, before any server is asked)."""
    a, b = twins
    before = _served_count(server, capsys)
    served = _run(args, server, a)
    assert _served_count(server, capsys) == before + answered, (
        "the server did not answer" if answered else "the server answered")
    return served, _in_process(args, b, capsys)


def test_entry_point_imports_no_jax_or_numpy():
    """--version, --help (top level and every subcommand) and usage errors, and the client
    module, in a fresh interpreter: neither JAX nor numpy is imported."""
    code = (
        "import sys\n"
        "from microfit import cli\n"
        "import microfit.cli._client\n"
        "cases = [['--version'], ['--help'], ['fit'], ['fit', 'x.csv', '--bogus'], ['nosuch'],\n"
        "         ['fit', 'x.csv', '--ndf', 'phong']]\n"
        "cases += [[name, '--help'] for name in cli.COMMANDS]\n"
        "codes = []\n"
        "for argv in cases:\n"
        "    try:\n"
        "        codes.append(cli.main(argv))\n"
        "    except SystemExit as exc:\n"
        "        codes.append(exc.code)\n"
        "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'numpy'))\n"
        "print('CODES', codes, 'HEAVY', heavy, file=sys.stderr)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    line = out.stderr.strip().splitlines()[-1]
    assert line.endswith("HEAVY []"), line
    codes = eval(line.split("CODES ")[1].split(" HEAVY")[0])  # a list of small ints
    assert codes[:6] == [0, 0, 2, 2, 2, 2] and set(codes[6:]) == {0}, codes


def test_folder_and_socket_are_private(server):
    folder = Path(server["XDG_RUNTIME_DIR"]) / "microfit"
    assert stat.S_IMODE(os.lstat(folder).st_mode) == 0o700
    info = os.lstat(folder / "server.sock")
    assert stat.S_ISSOCK(info.st_mode) and stat.S_IMODE(info.st_mode) == 0o600
    assert info.st_uid == os.getuid()


def _no_notices(text):
    """``text`` without the compile notices (a process says them only when it compiles:
    the server has, a fresh process may not have)."""
    return "".join(line for line in text.splitlines(keepends=True)
                   if not line.startswith("microfit: compiling"))


def test_fit_served_is_the_in_process_fit(server, twins, capsys):
    """Same status, same stdout and stderr but for the wall times, same JSON but for them."""
    served, local = _both(["fit", "t.csv", "-o", "fit.json"], server, twins, capsys)
    assert served.returncode == local.returncode == 0, (served.stderr, local.stderr)
    assert TIME_LINE.sub("", served.stdout) == TIME_LINE.sub("", local.stdout)
    assert _no_notices(served.stderr) == _no_notices(local.stderr)
    a, b = twins
    doc = json.loads((a / "fit.json").read_text())
    assert doc["fit"]["end_to_end_from"] == "process start"  # the client's, as a process's
    assert _strip_times(doc) == _strip_times(json.loads((b / "fit.json").read_text()))


def test_export_served_is_the_same_bytes(server, twins, capsys):
    args = ["export", "fit.json", "--to", "gltf", "-o", "m.gltf"]
    served, local = _both(args, server, twins, capsys)
    assert (served.returncode, served.stdout, _no_notices(served.stderr)) == \
        (local.returncode, local.stdout, _no_notices(local.stderr))
    a, b = twins
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir())
    for name in names:
        if name.endswith((".gltf", ".bin", ".uncertainty.json")):
            assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_path_errors_are_the_same_line(server, twins, capsys):
    """The path guard resolves relative paths against the client's folder: an existing
    output without --force gives the in-process line and status, and changes nothing."""
    a, _ = twins
    before = (a / "fit.json").read_bytes()
    served, local = _both(["fit", "t.csv", "-o", "fit.json"], server, twins, capsys)
    assert served.returncode == local.returncode == 2
    assert (served.stdout, served.stderr) == (local.stdout, local.stderr)
    assert len(served.stderr.splitlines()) == 1 and "fit.json" in served.stderr
    assert (a / "fit.json").read_bytes() == before


@pytest.fixture(scope="module")
def inputs(server, twins):
    """The twin folders get the same input bytes: a fit JSON (fitted once, copied), an 8 x 8
    capture (as tests/maps/test_maps*.py write them, copied) with a second manifest that names a
    missing image, and a table with a word where a number belongs on its line 7. The server then warms the 240-row programs of ``warmup``
    (into its memory and the executable cache), so that ``warmup`` compiles nothing served
    or in-process and prints the same count."""
    from data_synth.capture import write_capture

    from microfit import cli

    a, b = twins
    with chdir(a):  # in this process: nothing printed (-q), nothing served (a call)
        assert cli.main(["fit", "t.csv", "-o", "in.json", "-q"]) == 0
    shutil.copyfile(a / "in.json", b / "in.json")
    manifest = write_capture(a / "cap", 8, seed=1)
    doc = json.loads(manifest.read_text())
    doc["images"][7]["file"] = "images/gone.exr"
    (a / "cap" / "edited.json").write_text(json.dumps(doc))  # beside the images it names
    shutil.copytree(a / "cap", b / "cap")
    lines = (a / "t.csv").read_text().splitlines()
    header = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    row = lines[header + 2].split(",")
    row[1] = "abc"
    lines[header + 2] = ",".join(row)
    for folder in twins:
        (folder / "bad.csv").write_text("\n".join(lines[:header + 5]) + "\n")
    warmed = _run(["warmup", "--rows", ROWS, "-q"], server, a)
    assert warmed.returncode == 0, warmed.stderr
    return twins


def _tree(folder):
    """Every file and folder under ``folder``: relative name -> (mode, bytes; a JSON file:
    its value without the wall times and compile counts, :data:`TIME_KEYS`)."""
    entries = {}
    for path in sorted(folder.rglob("*")):
        mode = stat.S_IMODE(path.lstat().st_mode)
        data = path.read_bytes() if path.is_file() else None
        entries[str(path.relative_to(folder))] = (
            mode, _strip_times(json.loads(data)) if path.suffix == ".json" else data)
    return entries


#: The other subcommands, as (argv, answered by the server, what the command writes in its
#: folder). ``data-synth`` is no microfit subcommand: its own entry point
#: (``data_synth.cli:main``) never asks a server, so it always runs in-process.
EVERY_SUBCOMMAND = [
    pytest.param(["compare", "t.csv", "--models", "ggx", "-o", "cmp.json"], True, ["cmp.json"],
                 id="compare"),
    pytest.param(["preview", "in.json", "-o", "s.png", "--size", "16", "--samples", "2"], True,
                 ["s.png"], id="preview"),
    pytest.param(["warmup", "--rows", ROWS], True, [], id="warmup"),
    pytest.param(["fit-maps", "cap/capture.json", "--out-dir", "maps", "--tile-texels", "64"],
                 True, ["maps"], id="fit-maps"),
    pytest.param(["view", "in.json", "-o", "v.html"], True, ["v.html"], id="view"),
    pytest.param(["fit", "bad.csv", "-o", "x.json"], True, [], id="malformed-csv"),
    pytest.param(["fit-maps", "cap/edited.json", "--out-dir", "m2"], True, [],
                 id="manifest-names-a-missing-image"),
    pytest.param(["bench", "--help"], True, [], id="bench-help"),  # bench parses its own argv
    pytest.param(["stress", "--bogus"], True, [], id="stress-usage-error"),  # so does stress
    pytest.param(["--version"], False, [], id="version"),
    pytest.param(["--help"], False, [], id="help"),
    pytest.param(["fit-maps", "--help"], False, [], id="fit-maps-help"),
    pytest.param(["view", "in.json"], False, [], id="usage-error"),
]


@pytest.mark.parametrize("args, answered, writes", EVERY_SUBCOMMAND)
def test_every_subcommand_served_is_the_in_process_run(inputs, server, args, answered, writes,
                                                       capsys):
    """Same exit status, stdout and stderr (but for wall times and compile notices), and the
    same files, byte for byte (JSON but for its wall times and compile counts)."""
    a, b = inputs
    before = _tree(a)
    assert before == _tree(b)
    served, local = _both(args, server, inputs, capsys, answered=answered)
    assert served.returncode == local.returncode, (served.stderr, local.stderr)
    assert TIME_LINE.sub("", served.stdout) == TIME_LINE.sub("", local.stdout)
    assert _no_notices(served.stderr) == _no_notices(local.stderr)
    after = _tree(a)
    assert after == _tree(b)
    made = sorted({name.split("/")[0] for name in after if before.get(name) != after[name]})
    assert made == writes
    if served.returncode == 2:  # bad input: one line, the in-process one (compared above)
        lines = _no_notices(served.stderr).splitlines()
        assert len(lines) == 1 and lines[0].startswith("microfit: error: "), served.stderr
    else:
        assert served.returncode == 0 and (served.stdout or not answered), served.stderr


def test_a_served_run_that_compiles_says_so(server, twins, capsys):
    """A configuration no other test here fits: the server compiles it and says so on
    stderr, as a process that compiles does (a process says so if and only if it compiled:
    tests/cli/test_cli.py's cold and warm fits); the in-process twin, which loads it from the
    executable cache, writes the same fit but for the times and counts."""
    args = ["fit", "t.csv", "--masking", "smith-separable", "--loss", "relative", "-o",
            "cold.json"]
    served, local = _both(args, server, twins, capsys)
    assert served.returncode == local.returncode == 0, (served.stderr, local.stderr)
    docs = [json.loads((folder / "cold.json").read_text()) for folder in twins]
    assert docs[0]["fit"]["compiles"] > 0
    assert "microfit: compiling" in served.stderr, served.stderr
    assert _strip_times(docs[0]) == _strip_times(docs[1])


def test_each_request_has_its_own_temporary_folder(server, inputs, tmp_path, capsys):
    """``TMPDIR`` is read for each request, as by each process (:mod:`tempfile` keeps the
    folder it chose once): ``view`` makes its glTF in a temporary folder under the TMPDIR of
    the request, which therefore changes that folder (its modification time, set to 0)."""
    fit = inputs[0] / "in.json"
    before = _served_count(server, capsys)
    for name in ("one", "two"):
        folder = tmp_path / name
        folder.mkdir()
        os.utime(folder, ns=(0, 0))
        out = _run(["view", fit, "-o", f"{name}.html", "-q"], dict(server, TMPDIR=str(folder)),
                   tmp_path)
        assert out.returncode == 0, out.stderr
        assert folder.stat().st_mtime_ns != 0, f"{name}: the temporary folder was elsewhere"
        assert list(folder.iterdir()) == []
    assert _served_count(server, capsys) == before + 2


def test_what_a_request_imported_from_its_own_folders_is_forgotten(tmp_path):
    """``sys.path`` as before a request, and the modules it imported from a folder it added
    there forgotten (``bench --baseline DIR/FILE.py`` adds DIR): the next request's own
    ``helper.py`` is imported, not the last one's; what it imported from elsewhere stays."""
    from microfit.cli.serve import _forget_imports

    (tmp_path / "mf_serve_helper.py").write_text("X = 1\n")
    saved_path, saved_modules = sys.path[:], set(sys.modules)
    sys.path.insert(0, str(tmp_path))
    import mf_serve_helper  # noqa: F401
    import tabnanny  # noqa: F401  -- the standard library's: kept
    _forget_imports(saved_path, saved_modules)
    assert sys.path == saved_path
    assert "mf_serve_helper" not in sys.modules and "tabnanny" in sys.modules


def test_two_concurrent_clients_in_their_own_folders(server, tmp_path, capsys):
    folders = [tmp_path / "one", tmp_path / "two"]
    for seed, folder in enumerate(folders):
        folder.mkdir()
        _table(folder / "t.csv", seed=10 + seed, preset="gold" if seed == 0 else "copper")
    before = _served_count(server, capsys)
    procs = [subprocess.Popen(CMD + ["fit", "t.csv", "-o", "out.json", "-q"], cwd=folder,
                              env=server, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for folder in folders]
    for proc in procs:
        assert proc.wait(timeout=600) == 0, proc.stderr.read()
    assert _served_count(server, capsys) == before + 2
    f0 = [json.loads((f / "out.json").read_text())["parameters"]["f0"]["value"] for f in folders]
    assert f0[0] != f0[1]  # each fitted its own folder's table
    assert sorted(p.name for p in folders[0].iterdir()) == ["out.json", "t.csv", "t.truth.json"]


def test_another_version_is_refused_and_runs_in_process(server, twins, capsys):
    code = ("import sys, microfit\nmicrofit.__version__ = '0.0.0-other'\n"
            "from microfit.cli import main\nsys.argv[1:] = ['fit', 'missing.csv', '-o', 'x.json']\n"
            "sys.exit(main())\n")
    before = _served_count(server, capsys)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=server, cwd=twins[0], timeout=600)
    lines = _no_notices(out.stderr).splitlines()
    assert len(lines) == 2, out.stderr
    assert "not this microfit" in lines[0] and "version 0.1" in lines[0], lines[0]
    assert lines[1].startswith("microfit: error:") and out.returncode == 2
    assert _served_count(server, capsys) == before


def test_a_stale_socket_or_a_public_folder_falls_back(tmp_path, twins, capsys):
    """A socket nobody listens on (a killed server's), and a folder others may enter: one
    line each, then the in-process run; with MICROFIT_SERVER=auto a new server answers."""
    runtime = tmp_path / "rt"
    folder = runtime / "microfit"
    folder.mkdir(parents=True)
    os.chmod(runtime, 0o700)
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(folder / "server.sock"))
    dead.close()  # the file stays, nothing listens
    os.chmod(folder / "server.sock", 0o600)
    env = _env(runtime)
    for mode, words in ((0o755, "has mode 0755"), (0o700, "no server answers")):
        os.chmod(folder, mode)
        out = _run(["fit", "missing.csv", "-o", "x.json"], env, twins[0])
        lines = _no_notices(out.stderr).splitlines()
        assert len(lines) == 2 and words in lines[0], out.stderr
        assert lines[1].startswith("microfit: error:") and out.returncode == 2
    os.chmod(folder, 0o755)
    refused = _run(["serve"], env, "/")  # a server will not use a public folder either
    assert refused.returncode == 2 and "has mode 0755" in refused.stderr
    assert len(refused.stderr.splitlines()) == 1
    # MICROFIT_SERVER=auto: the crashed server's socket is replaced by a new server that
    # answers this very call (one line says so).
    os.chmod(folder, 0o700)
    auto = _run(["fit", "missing.csv", "-o", "x.json"], dict(env, MICROFIT_SERVER="auto"),
                twins[0])
    lines = _no_notices(auto.stderr).splitlines()
    try:
        assert len(lines) == 2 and "did not answer" in lines[0] and "started" in lines[0], lines
        assert lines[1].startswith("microfit: error:") and auto.returncode == 2
        assert _served_count(env, capsys) == 1
    finally:
        assert "stopped" in _run(["serve", "--stop"], env, "/").stdout


#: Python started as a shell starts a command: SIGINT at its default disposition. A test
#: process may run with SIGINT ignored (measured: the suite's xdist worker, after files run
#: before this one; cause not found), and an ignored signal is inherited across exec, so a
#: client started from it cannot be interrupted. This sets the default, then execs the command.
INTERRUPTIBLE = [sys.executable, "-c",
                 "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
                 "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])"]


def test_interrupted_client_leaves_only_whole_files(server, tmp_path, capsys):
    """Ctrl-C in the client mid-run: status 130, the in-process message, every JSON written
    is whole, no temporary file; the server serves the next request."""
    n = 40
    for i in range(n):
        _table(tmp_path / f"t{i:02d}.csv", seed=100 + i)
    client = subprocess.Popen(INTERRUPTIBLE + CMD[1:] + ["fit", ".", "--out-dir", "out", "-q"],
                              cwd=tmp_path, env=server, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE)
    out = tmp_path / "out"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and not (
            out.is_dir() and any(not p.name.startswith(".") for p in out.iterdir())):
        time.sleep(0.02)  # until a first JSON is whole (a temporary file is ".NAME...tmp")
    client.send_signal(signal.SIGINT)
    assert client.wait(timeout=120) == 130
    assert client.stderr.read().decode().strip().endswith("microfit: interrupted")
    written = sorted(out.iterdir())
    assert 0 < len(written) < n
    for path in written:
        assert path.suffix == ".json", path
        json.loads(path.read_text())
    assert _served_count(server, capsys) is not None
    again = _run(["fit", "t00.csv", "-o", "again.json", "-q"], server, tmp_path)
    assert again.returncode == 0, again.stderr


def test_killed_server_then_stop_cleans_up(server, twins):
    """Last: kill the module's server (SIGKILL); the next call says so in one line and runs
    in-process; ``serve --stop`` removes the dead socket."""
    pid = int(re.search(r"pid (\d+)", _run(["serve", "--status"], server, "/").stdout).group(1))
    os.kill(pid, signal.SIGKILL)
    sock = Path(server["XDG_RUNTIME_DIR"]) / "microfit" / "server.sock"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.02)
    assert sock.exists()
    out = _run(["fit", "missing.csv", "-o", "x.json"], server, twins[0])
    lines = _no_notices(out.stderr).splitlines()
    assert len(lines) == 2 and "no server answers" in lines[0], out.stderr
    assert out.returncode == 2
    assert "crashed" in _run(["serve", "--stop"], server, "/").stdout
