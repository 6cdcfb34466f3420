"""`microfit bench` end to end on a tiny matrix: valid CSV, JSON, PNG and Markdown; its command
line refuses bad use with one line before any work."""

import csv
import json

import pytest

from microfit.tools import bench
from microfit.fitting import SOLVERS

TINY = [dict(bench.DEFAULT, n=256, coarse=2000), dict(bench.DEFAULT, n=256, starts=1)]


def test_bench_tiny_matrix_writes_outputs(tmp_path):
    out = bench.run_bench(TINY, seeds=1, skip=False, imports=False)
    paths = bench.write_outputs(out, tmp_path, "microfit bench (test)")
    rows = list(csv.DictReader(paths["csv"].open()))
    assert [r["label"] for r in rows] == [r["label"] for r in out["rows"]]
    assert all(r["error"] == "" and float(r["wall_s"]) > 0 for r in rows)
    assert all(float(r["rel_err"]) < 0.05 for r in rows)
    assert any(r["pareto"] == "True" for r in rows)
    data = json.loads(paths["json"].read_text())
    assert len(data["rows"]) == 2
    assert paths["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "![Pareto plot](bench_pareto.png)" in paths["md"].read_text()
    with pytest.raises(FileExistsError):
        bench.write_outputs(out, tmp_path)


def test_pareto_front():
    rows = [dict(wall_s=1, rel_err=1), dict(wall_s=2, rel_err=0.5), dict(wall_s=3, rel_err=2),
            dict(wall_s=0.5, rel_err=3, error="")]
    assert sorted(bench.pareto_front(rows)) == [0, 1, 3]


def test_pareto_front_is_per_problem():
    """A fast fit of a small table must not knock a fit of a large table off its front."""
    rows = [dict(model="iso", n=1000, wall_s=0.001, rel_err=1e-3),
            dict(model="iso", n=1000, wall_s=0.002, rel_err=2e-3),
            dict(model="iso", n=10**5, wall_s=0.05, rel_err=1e-4),
            dict(model="iso", n=10**5, wall_s=0.04, rel_err=2e-4),
            dict(model="iso", n=1000, wall_s=0.003, rel_err=1.5e-4)]
    assert bench.pareto_by_problem(rows) == {0, 2, 3, 4}
    assert sorted(bench.pareto_front(rows)) == [0, 2, 4]


def test_import_table_reports_optional_packages():
    rows = bench.import_table(repeats=1, paths=["import microfit"])
    first = rows[0]
    assert first["path"] == "import microfit" and first["error"] == ""
    assert first["optional_imported"] == "none"


def test_matrices():
    full = bench.default_matrix()
    assert {c["solver"] for c in full} == set(SOLVERS)
    assert {c["dtype"] for c in full} == {"float32", "float64"}
    assert {c["n"] for c in full} >= {1_000, 10_000, 100_000, 1_000_000}
    assert any(c["coarse"] is None for c in full) and any(c["starts"] == 1 for c in full)
    assert {c["method"] for c in full} == {"lsq", "posterior"}
    assert len(bench.quick_matrix()) <= 5


def test_outputs_are_refused_before_the_work(tmp_path, capsys):
    """A missing --out-dir folder or an existing output: exit 2, one line, nothing written,
    and no folder created (the bench once made benchmarks/results/ wherever it ran)."""
    missing = tmp_path / "nowhere" / "results"
    assert bench.main(["--quick", "--out-dir", str(missing), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such folder" in err and not missing.parent.exists()
    (tmp_path / "bench.md").write_text("old")
    assert bench.main(["--quick", "--out-dir", str(tmp_path), "-q"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (tmp_path / "bench.md").read_text() == "old"


@pytest.mark.parametrize("argv", [["--bogus"], ["--seeds", "x"]])
def test_bad_options_are_one_line(argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        bench.main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and "usage" not in err, err


def test_a_bad_baseline_is_one_line(capsys):
    assert bench.main(["--baseline", "nofile"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "FILE.py:FUNCTION" in err, err


def test_help_states_the_measured_time_and_the_right_sense(capsys):
    with pytest.raises(SystemExit):
        bench.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"--quick a small matrix ({bench.QUICK_TIME}; the full matrix takes" in text
    assert "--no-skip-table leave out the eval/fit cost table" in text


def test_progress_is_silent_off_a_terminal(capsys):
    import io

    from microfit.tools.progress import Progress

    stream = io.StringIO()  # not a terminal
    with Progress(3, "bench", stream=stream) as progress:
        assert not progress.enabled
        with progress.task("one"):
            progress.write("a line")
    assert stream.getvalue() == ""
