"""The ``microfit`` command.

The fits, ``--quiet``, ``--help`` and one bad input run as a user runs them, in a
subprocess, with ``MICROFIT_CACHE_DIR`` set to one temporary directory for this module (the
persistent compilation cache is isolated from the user's and from other test runs). The
``--fix`` fits and the many-table run, whose compiled solves this process already holds, call
``microfit.cli.main`` in-process (each subprocess costs a JAX import); the corpus of bad
invocations is ``test_cli_corpus.py``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import cli_in_process

ROOT = Path(__file__).resolve().parents[2]
GOLD = ROOT / "examples" / "data" / "gold_goniometer.csv"
PLASTIC = ROOT / "examples" / "data" / "rough_plastic_random.csv"
CMD = [sys.executable, "-m", "microfit.cli"]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    out = dict(os.environ)
    out["MICROFIT_CACHE_DIR"] = str(tmp_path_factory.mktemp("jax-cache"))
    out.pop("JAX_ENABLE_X64", None)
    return out


def _run(args, env, cwd=None):
    return subprocess.run(CMD + [str(a) for a in args], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=300)


def _assert_one_line_error(proc, *fragments):
    err = proc.stderr.strip()
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(err.splitlines()) == 1, proc.stderr
    assert err.startswith("microfit: error:"), err
    for fragment in fragments:
        assert fragment in err, (fragment, err)
    assert proc.stdout == "", proc.stdout


# --------------------------------------------------------------------------- fitting


def test_fit_gold_cold_then_warm(env, tmp_path):
    """Fit the bundled gold table twice: the summary is printed, the JSON is written, and
    the second process compiles nothing (every program comes from the persistent cache)."""
    runs = []
    figure = tmp_path / "warm.png"
    for name, more in (("cold.json", []), ("warm.json", ["--plot", figure])):
        out = tmp_path / name
        proc = _run(["fit", GOLD, "-o", out] + more, env)
        assert proc.returncode == 0, proc.stderr
        assert "Traceback" not in proc.stderr
        runs.append((proc, json.loads(out.read_text())))
    (cold, doc_cold), (warm, doc_warm) = runs
    # The fit report (microfit/fitting/report.py; its content is checked in test_report.py).
    lines = warm.stdout.splitlines()
    assert lines[0] == "[[Model]]" and "GGX" in lines[1]
    rows = {line.split()[0]: line for line in lines if line.startswith("    ") and line.split()}
    for name in ("alpha", "roughness", "f0"):
        assert name in rows, warm.stdout
    assert "= True (converged)" in warm.stdout
    assert "reduced chi-square" in warm.stdout and "time" in warm.stdout
    # Every file written is named, then the time of the whole run (the figure included).
    assert lines[-3] == f"wrote {tmp_path / 'warm.json'}" and lines[-2] == f"wrote {figure}"
    assert lines[-1].endswith(" s end to end, from process start"), lines[-1]
    assert figure.stat().st_size > 0
    # The JSON: same data, same result; gold's alpha is 0.09 (roughness 0.3).
    assert doc_cold["data"]["path"].endswith("gold_goniometer.csv")
    assert doc_cold["data"]["n_samples"] == doc_warm["data"]["n_samples"] == 1950
    assert doc_cold["parameters"]["alpha"] == doc_warm["parameters"]["alpha"]
    alpha = doc_warm["parameters"]["alpha"]
    assert abs(alpha["value"] - 0.09) < 5 * alpha["stderr"]
    # Timings are recorded separately, end to end from the process start (covers them all).
    for doc in (doc_cold, doc_warm):
        fit = doc["fit"]
        assert fit["end_to_end_from"] == "process start"
        parts = fit["load_time_s"] + fit["compile_time_s"] + fit["fit_time_s"]
        assert 0 <= fit["load_time_s"] and 0 <= fit["fit_time_s"] and parts <= fit["end_to_end_s"]
    # Cold: programs compiled; warm: none, each one loaded from the cache instead.
    assert doc_cold["fit"]["compiles"] > 0
    assert doc_warm["fit"]["compiles"] == 0
    assert doc_warm["fit"]["executables_loaded"] > 0
    # A first run says that it compiles (on stderr, terminal or not); a warm one has no cause.
    assert "microfit: compiling" in cold.stderr and "cached for later runs" in cold.stderr
    assert "microfit: compiling" not in warm.stderr, warm.stderr


def test_fit_quiet(env, tmp_path):
    """``--quiet`` prints nothing at all (run after the cold fit: the cache is warm)."""
    out = tmp_path / "quiet.json"
    proc = _run(["fit", GOLD, "-o", out, "--quiet"], env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "" and proc.stderr == ""
    assert json.loads(out.read_text())["fit"]["converged"] is True


def test_fit_fixed_f0_and_dropped_rows(capsys, monkeypatch, tmp_path):
    """``--fix f0=0.04``: F0 is held (stderr 0, fixed, not in the covariance);
    ``--drop-invalid`` reports the dropped row in one line, and ``--quiet`` not at all.

    In this process: after dropping the bad row the table has the configuration and shapes
    of test_fit.py's fixed-F0 fit, so nothing is compiled again when the whole suite runs.
    """
    lines = PLASTIC.read_text().splitlines()
    first = next(i for i, line in enumerate(lines) if not line.startswith("#")) + 1
    bad = lines[first].split(",")
    bad[4] = "-0.5"  # a negative BRDF value in the r column
    data = tmp_path / "plastic.csv"
    data.write_text("\n".join(lines + [",".join(bad)]) + "\n")
    out = tmp_path / "plastic.json"
    argv = ["fit", data, "-o", out, "--diffuse", "--fix", "f0=0.04", "--drop-invalid"]
    proc = _main(argv, capsys, monkeypatch)
    assert proc.returncode == 0, proc.stderr
    assert "fixed: f0 = 0.04 (all channels)" in proc.stdout
    assert proc.stderr.splitlines() == [proc.stderr.strip()], proc.stderr
    assert proc.stderr.startswith("warning: ") and "dropped 1 of 2001 rows" in proc.stderr
    assert f"line {len(lines) + 1}" in proc.stderr
    doc = json.loads(out.read_text())
    f0 = doc["parameters"]["f0"]
    assert f0["value"] == [0.04] * 3 and f0["stderr"] == [0.0] * 3 and f0["fixed"] is True
    assert doc["covariance"]["names"] == ["alpha", "diffuse_albedo[0]", "diffuse_albedo[1]",
                                          "diffuse_albedo[2]"]
    assert doc["model"]["diffuse"] is True and doc["data"]["n_samples"] == 2000
    quiet = _main(argv + ["--quiet", "--force"], capsys, monkeypatch)
    assert quiet.returncode == 0 and quiet.stdout == "" and quiet.stderr == "", quiet
    # --fix roughness=R is perceptual (alpha = R^2 under the default convention, alpha = R
    # under the linear one); comma-separated values are per channel.
    from microfit import Model
    from microfit.cli import parse_fix

    assert parse_fix(["roughness=0.6", "f0=0.9,0.6,0.5"], Model()) == {
        "alpha": pytest.approx(0.36, rel=1e-12), "f0": [0.9, 0.6, 0.5]}
    assert parse_fix(["roughness_x=0.5"], Model(anisotropic=True, roughness_convention="linear")) == {
        "alpha_x": pytest.approx(0.5, rel=1e-12)}


# --------------------------------------------------------------------------- bad input


def _malformed_csv(tmp_path):
    """The gold table with a non-numeric cell in the r column of its second data row."""
    text = GOLD.read_text().splitlines()
    header = next(i for i, line in enumerate(text) if not line.startswith("#"))
    row = text[header + 2].split(",")
    row[4] = "abc"
    text[header + 2] = ",".join(row)
    path = tmp_path / "malformed.csv"
    path.write_text("\n".join(text) + "\n")
    return path, header + 3  # the 1-based line number of that row


def test_bad_input_in_a_subprocess(env, tmp_path):
    """The real exit path (``sys.exit(main())``): status 2, one line, no traceback."""
    malformed, line = _malformed_csv(tmp_path)
    proc = _run(["fit", malformed, "-o", tmp_path / "out.json"], env)
    _assert_one_line_error(proc, "malformed.csv", f"line {line}", "column 'r'", "abc")
    assert not (tmp_path / "out.json").exists()


def _main(argv, capsys, monkeypatch):
    """``microfit.cli.main`` in this process: ``(status, stdout, stderr)``.

    The persistent compilation cache is not switched on here (that would change this test
    process's JAX configuration); no case below gets as far as compiling.
    """
    from microfit.cli import fit as cli_fit

    monkeypatch.setattr(cli_fit, "enable_compilation_cache", lambda: None)
    return cli_in_process(argv, capsys)


def test_many_tables_one_bad(capsys, monkeypatch, tmp_path):
    """``fit DIR --out-dir OUT``: each table fitted and written, the bad one reported in one
    line and skipped, a summary table, exit status 2 (not every table fitted); the second
    table of the same configuration and shape compiles nothing. Then ``-o`` through a
    symbolic link (with ``-f``) writes the file it points to and keeps the link.

    Same configuration and shapes as test_fit_fixed_f0_and_dropped_rows (nothing new to
    compile when the whole module runs).
    """
    tables = tmp_path / "tables"
    tables.mkdir()
    lines = PLASTIC.read_text().splitlines()
    first = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    body = "\n".join(lines[: first + 2001]) + "\n"  # 2000 rows, as after --drop-invalid
    (tables / "a.csv").write_text(body)
    (tables / "b.csv").write_text(body)
    malformed, line = _malformed_csv(tmp_path)
    (tables / "bad.csv").write_text(malformed.read_text())
    out = tmp_path / "fits"
    flags = ["--diffuse", "--fix", "f0=0.04"]
    proc = _main(["fit", tables, "--out-dir", out] + flags, capsys, monkeypatch)
    assert proc.returncode == 2, proc
    assert sorted(p.name for p in out.iterdir()) == ["a.json", "b.json"]
    errors = proc.stderr.splitlines()
    assert len(errors) == 1 and errors[0].startswith("microfit: error: "), proc.stderr
    assert "bad.csv" in errors[0] and f"line {line}" in errors[0] and "(skipped)" in errors[0]
    summary = proc.stdout.splitlines()
    assert summary[0].split()[:3] == ["table", "rows", "converged"], proc.stdout
    assert [row.split()[0] for row in summary[1:4]] == [str(tables / n) for n in
                                                         ("a.csv", "b.csv", "bad.csv")]
    assert summary[-1].startswith("fitted 2 of 3 tables")
    docs = [json.loads((out / n).read_text()) for n in ("a.json", "b.json")]
    assert docs[0]["parameters"] == docs[1]["parameters"]
    assert all(doc["fit"]["converged"] is True for doc in docs)
    assert docs[1]["fit"]["compiles"] == 0
    # All good: exit 0, and -q prints nothing (the results exist: -f to overwrite them).
    (tables / "bad.csv").unlink()
    quiet = _main(["fit", tables, "--out-dir", out, "-q", "-f"] + flags, capsys, monkeypatch)
    assert (quiet.returncode, quiet.stdout, quiet.stderr) == (0, "", "")
    # A symlink as -o is written through: the link stays, its target gets the JSON.
    target = tmp_path / "target.json"
    target.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    proc = _main(["fit", tables / "a.csv", "-o", link, "-f", "-q"] + flags, capsys, monkeypatch)
    assert proc.returncode == 0, proc
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert json.loads(target.read_text())["parameters"] == docs[0]["parameters"]


def test_version(capsys, monkeypatch):
    import microfit

    proc = _main(["--version"], capsys, monkeypatch)
    assert proc.returncode == 0 and proc.stdout.strip() == f"microfit {microfit.__version__}"


# --------------------------------------------------------------------------- help


def test_help_shows_examples(env, capsys, monkeypatch):
    proc = _run(["fit", "--help"], env)
    assert proc.returncode == 0
    assert "examples:" in proc.stdout
    assert "microfit fit examples/data/gold_goniometer.csv -o gold.json" in proc.stdout
    assert "--fix f0=0.04" in proc.stdout
    for flag in ("--ndf", "--anisotropic", "--masking", "--fresnel", "--diffuse", "--loss",
                 "--fix", "-f, --force", "-q, --quiet", "--out-dir"):
        assert flag in proc.stdout, flag
    # The documented exit status and path rules (symlinks written through).
    assert "exit status: 0 every table fitted and converged; 1" in proc.stdout
    assert "symbolic link as an output is written through" in proc.stdout
    top = _main(["--help"], capsys, monkeypatch)
    assert top.returncode == 0 and "examples:" in top.stdout


def test_warmup_leaves_nothing_to_compile(capsys, monkeypatch):
    """``microfit warmup --rows 64`` compiles the default configuration's programs for the
    64-row bucket: a later fit of a 50-row table (same bucket) compiles nothing."""
    from microfit import Model, fit
    from microfit.cli import warmup
    from microfit.cache import COMPILE_STATS

    monkeypatch.setattr(warmup, "enable_compilation_cache", lambda: None)
    proc = _main(["warmup", "--rows", "64"], capsys, monkeypatch)
    assert proc.returncode == 0, proc
    assert proc.stdout.startswith("warmed 1 configuration x 1 row count: "), proc.stdout
    before = COMPILE_STATS["count"]
    fit(warmup.synthetic_table(Model(), 50, seed=7), Model())
    assert COMPILE_STATS["count"] == before


def test_end_to_end_clock_falls_back_without_proc(monkeypatch):
    """Where the OS does not tell the process start, "end to end" says what it measures."""
    from microfit.cli import _clock

    assert _clock.since_start().from_process_start  # Linux: /proc/self/stat

    def no_proc():
        raise OSError("no /proc here")

    monkeypatch.setattr(_clock, "_proc_start_ticks", no_proc)
    assert not _clock.since_start().from_process_start
