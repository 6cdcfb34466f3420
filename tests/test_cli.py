"""The ``microfit`` command.

The fits, ``--quiet``, ``--help`` and one bad input run as a user runs them, in a
subprocess, with ``MICROFIT_CACHE_DIR`` set to one temporary directory for this module (the
persistent compilation cache is isolated from the user's and from other test runs). The
many bad-input cases, which never reach the solver, and the ``--fix`` fit, whose compiled
solve this process already holds, call ``microfit.cli.main`` in-process (each subprocess
costs a JAX import).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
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
    t0 = time.perf_counter()
    proc = subprocess.run(CMD + [str(a) for a in args], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=300)
    return proc, time.perf_counter() - t0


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
    the second run (persistent compilation cache) is faster and compiles less."""
    runs = []
    for name in ("cold.json", "warm.json"):
        out = tmp_path / name
        proc, wall = _run(["fit", GOLD, "-o", out], env)
        assert proc.returncode == 0, proc.stderr
        assert "Traceback" not in proc.stderr
        runs.append((proc, wall, json.loads(out.read_text())))
    (cold, t_cold, doc_cold), (warm, t_warm, doc_warm) = runs
    print(f"CLI gold fit end to end: cold {t_cold:.2f} s (compile "
          f"{doc_cold['fit']['compile_time_s']:.2f} s), warm {t_warm:.2f} s (compile "
          f"{doc_warm['fit']['compile_time_s']:.2f} s)")
    # The fit report (microfit/fitting/report.py; its content is checked in test_report.py).
    lines = warm.stdout.splitlines()
    assert lines[0] == "[[Model]]" and "GGX" in lines[1]
    rows = {line.split()[0]: line for line in lines if line.startswith("    ") and line.split()}
    for name in ("alpha", "roughness", "f0"):
        assert name in rows, warm.stdout
    assert "= True (converged)" in warm.stdout
    assert "reduced chi-square" in warm.stdout and "time" in warm.stdout
    assert lines[-1].startswith("wrote ")
    # The JSON: same data, same result; gold's alpha is 0.09 (roughness 0.3).
    assert doc_cold["data"]["path"].endswith("gold_goniometer.csv")
    assert doc_cold["data"]["n_samples"] == doc_warm["data"]["n_samples"] == 1950
    assert doc_cold["parameters"]["alpha"] == doc_warm["parameters"]["alpha"]
    alpha = doc_warm["parameters"]["alpha"]
    assert abs(alpha["value"] - 0.09) < 5 * alpha["stderr"]
    # Warm: the executables come from the persistent cache.
    assert doc_warm["fit"]["compile_time_s"] < 0.5 * doc_cold["fit"]["compile_time_s"]
    assert t_warm < t_cold


def test_fit_quiet(env, tmp_path):
    """``--quiet`` prints nothing at all (run after the cold fit: the cache is warm)."""
    out = tmp_path / "quiet.json"
    proc, _ = _run(["fit", GOLD, "-o", out, "--quiet"], env)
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
    from microfit.cli._common import parse_fix

    assert parse_fix(["roughness=0.6", "f0=0.9,0.6,0.5"], Model()) == {
        "alpha": pytest.approx(0.36, rel=1e-12), "f0": [0.9, 0.6, 0.5]}
    assert parse_fix(["roughness_x=0.5"], Model(roughness_convention="linear")) == {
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
    proc, _ = _run(["fit", malformed, "-o", tmp_path / "out.json"], env)
    _assert_one_line_error(proc, "malformed.csv", f"line {line}", "column 'r'", "abc")
    assert not (tmp_path / "out.json").exists()


def _main(argv, capsys, monkeypatch):
    """``microfit.cli.main`` in this process: ``(status, stdout, stderr)``.

    The persistent compilation cache is not switched on here (that would change this test
    process's JAX configuration); no case below gets as far as compiling.
    """
    from microfit import cli
    from microfit.cli import fit as cli_fit

    monkeypatch.setattr(cli_fit, "enable_compilation_cache", lambda: None)
    try:
        status = cli.main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        status = exc.code
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(argv, status, out, err)


def test_bad_input_exits_2_with_one_line(capsys, monkeypatch, tmp_path):
    """Each kind of bad input: exit status 2, one line naming the problem, no traceback."""
    existing = tmp_path / "existing.json"
    existing.write_text("keep me")
    malformed, line = _malformed_csv(tmp_path)
    out = tmp_path / "out.json"
    cases = {
        "missing file": (["fit", tmp_path / "nope.csv", "-o", out], ["nope.csv", "no such file"]),
        "malformed csv": (["fit", malformed, "-o", out],
                          ["malformed.csv", f"line {line}", "column 'r'"]),
        "unknown --fix": (["fit", GOLD, "-o", out, "--fix", "alpha_x=0.1"],
                          ["cannot fix 'alpha_x'", "alpha, f0"]),
        "existing output": (["fit", GOLD, "-o", existing], ["existing.json", "--force"]),
        "bad --fix syntax": (["fit", GOLD, "-o", out, "--fix", "f0"], ["NAME=VALUE"]),
        "bad --fix value": (["fit", GOLD, "-o", out, "--fix", "f0=abc"], ["'abc'"]),
        "fix out of range": (["fit", GOLD, "-o", out, "--fix", "f0=2"], ["f0", "outside"]),
        "missing directory": (["fit", GOLD, "-o", tmp_path / "no" / "dir.json"],
                              ["does not exist"]),
        "output is a directory": (["fit", GOLD, "-o", tmp_path, "--force"],
                                  ["is a directory"]),
        "unknown choice": (["fit", GOLD, "-o", out, "--ndf", "phong"], ["'phong'"]),
        "no output": (["fit", GOLD], ["-o/--output"]),
        "no command": ([], ["command"]),
    }
    failures = []
    for name, (argv, fragments) in cases.items():
        try:
            _assert_one_line_error(_main(argv, capsys, monkeypatch), *fragments)
        except AssertionError as err:
            failures.append(f"{name}: {err}")
    assert not failures, "\n".join(failures)
    assert existing.read_text() == "keep me"
    assert not out.exists()


# --------------------------------------------------------------------------- help


def test_help_shows_examples(env, capsys, monkeypatch):
    proc, _ = _run(["fit", "--help"], env)
    assert proc.returncode == 0
    assert "examples:" in proc.stdout
    assert "microfit fit examples/data/gold_goniometer.csv -o gold.json" in proc.stdout
    assert "--fix f0=0.04" in proc.stdout
    for flag in ("--ndf", "--anisotropic", "--masking", "--fresnel", "--diffuse", "--loss",
                 "--fix", "--force", "--quiet"):
        assert flag in proc.stdout, flag
    top = _main(["--help"], capsys, monkeypatch)
    assert top.returncode == 0 and "examples:" in top.stdout
