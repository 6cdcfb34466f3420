"""Bad invocations of ``microfit`` (the corpus in ``tests/data/cli/cases.json``).

Each case runs ``microfit.cli.main`` in this process (a subprocess per case would cost a JAX
import each) and must: exit with status 2, print exactly one line on stderr starting with
``microfit: error:`` and holding the case's expected fragment, with no control character
(the terminal never sees an ESC or BEL from a user's string), print nothing on stdout, and
leave the case folder exactly as it was (nothing created, nothing changed: names, types,
sizes, contents, link targets).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CASES = json.loads((ROOT / "tests" / "data" / "cli" / "cases.json").read_text())["cases"]
GOLD = ROOT / "examples" / "data" / "gold_goniometer.csv"
PLASTIC = ROOT / "examples" / "data" / "rough_plastic_random.csv"


def _case_folder(root):
    """The files every case may name (see the corpus's description)."""
    shutil.copy(GOLD, root / "in.csv")
    shutil.copy(PLASTIC, root / "other.csv")
    (root / "existing.json").write_text("keep me")
    os.mkfifo(root / "fifo")
    os.symlink("existing.json", root / "link.json")
    os.symlink("in.csv", root / "inlink.json")
    os.link(root / "in.csv", root / "hard.csv")
    for folder in ("sub", "empty", "outdir", "twins/a", "twins/b"):
        (root / folder).mkdir(parents=True)
    for twin in ("a", "b"):
        shutil.copy(PLASTIC, root / "twins" / twin / "x.csv")
    (root / "outdir" / "in.json").write_text("an earlier result")


def _setup(root, spec):
    """A case's extra file: ``NAME`` (a regular file) or ``NAME -> TARGET`` (a symlink)."""
    name, _, target = (part.strip() for part in spec.partition("->"))
    if target:
        os.symlink(target, root / name)
    else:
        (root / name).write_text("keep me too")


def _snapshot(root):
    """Everything under ``root``: type, size, content digest, link target (FIFOs unopened)."""
    state = {}
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            path = Path(folder) / name
            st = path.lstat()
            entry = (st.st_mode, st.st_size, st.st_mtime_ns)
            if path.is_symlink():
                entry += (os.readlink(path),)
            elif path.is_file():
                entry += (hashlib.sha256(path.read_bytes()).hexdigest(),)
            state[str(path.relative_to(root))] = entry
    return state


def _fill(text, root):
    return text.replace("{out}", str(root / "out.json")).replace("{dir}", str(root))


def _main(argv, capsys, monkeypatch):
    """``microfit.cli.main(argv)`` here: ``(status, stdout, stderr)``; no persistent cache."""
    from microfit import cli
    from microfit.cli import fit as cli_fit

    monkeypatch.setattr(cli_fit, "enable_compilation_cache", lambda: None)
    try:
        status = cli.main(argv)
    except SystemExit as exc:  # argparse (--help, usage errors)
        status = exc.code
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(argv, status, out, err)


def test_corpus_is_large_and_unique():
    names = [case["name"] for case in CASES]
    assert len(names) >= 25 and len(set(names)) == len(names)


@pytest.mark.parametrize("case", CASES, ids=[c["name"] for c in CASES])
def test_bad_invocation(case, tmp_path, capsys, monkeypatch):
    root = tmp_path / "case"
    root.mkdir()
    _case_folder(root)
    if "setup" in case:
        _setup(root, case["setup"])
    before = _snapshot(root)
    argv = [_fill(a, root) for a in case["argv"]]
    proc = _main(argv, capsys, monkeypatch)
    err = proc.stderr
    assert proc.returncode == 2, (proc.returncode, proc.stdout, err)
    assert err.endswith("\n") and err.count("\n") == 1, err
    line = err[:-1]
    assert line.startswith("microfit: error: "), line
    assert line.isprintable(), f"control characters reach the terminal: {line!r}"
    assert _fill(case["expect"], root) in line, line
    assert "Traceback" not in err
    assert proc.stdout == ""
    assert _snapshot(root) == before, "the run created or changed a file"
