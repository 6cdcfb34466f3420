"""`microfit stress`: zero NaN/Inf and zero false "converged", every section of the grid run.

The suite runs every section of the quick grid on its smallest cases, once for the module:
eval on the multiscatter configuration (the one tests/core/test_stability.py's covering set
lacks), sampling on the anisotropic GGX VNDF sampler, the albedo table and all nine fits;
each test asserts one count. The whole quick grid (the second eval configuration and the
Beckmann VNDF sampler too, whose derivatives, once NaN, see benchmarks/results/stress.md,
Findings 2, are fixed: tests/core/test_sampling.py::test_beckmann_vndf_sample_derivatives)
is asserted, count by count, by ``python -m benchmarks.check_stress`` ([house] issue 23).
"""

import json

import numpy as np
import pytest

from microfit.tools import stress

#: The smallest case of each section of the quick grid (benchmarks/check_stress.py runs all).
EVAL_MODEL = dict(ndf="ggx", multiscatter=True)
SAMPLER = (dict(ndf="ggx", anisotropic=True), "vndf")


@pytest.fixture(scope="module")
def report():
    import microfit

    quick_eval = [m for m in stress.eval_configs(True) if m == microfit.Model(**EVAL_MODEL)]
    quick_sampler = [(m, s) for m, s in stress.sampler_cases(True)
                     if (m, s) == (microfit.Model(**SAMPLER[0]), SAMPLER[1])]
    assert len(quick_eval) == len(quick_sampler) == 1  # still cases of the quick grid
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(stress, "eval_configs", lambda quick: quick_eval)
        patch.setattr(stress, "sampler_cases", lambda quick: quick_sampler)
        return stress.run_stress(quick=True)


def _nan_inf(report):
    keys = [k for k, v in report["failed"].items() if v
            and not any(t in k for t in ("wrong", "below horizon", "< 0", "!=", "outside",
                                         "raised"))]
    return {k: report["failed"][k] for k in keys}


def test_quick_grid_covers_every_section(report):
    checked = report["checked"]
    assert any(k.startswith("eval ") and "jacfwd" in k for k in checked)
    assert any(k.startswith("eval ") and "grad[" in k for k in checked)
    assert any(k.startswith("sample ") and "jacfwd" in k for k in checked)
    assert any(k.startswith("LUT ") and "/dalpha" in k for k in checked)
    assert report["notes"] == []
    assert all(report["checked"][k] > 0 for k in checked)
    assert len(report["fits"]) >= 9
    assert {r["geometry"] for r in report["fits"]} >= {"random", "in-plane", "backscatter",
                                                       "single-incidence"}
    assert any(r["n"] == 10 for r in report["fits"])


def test_no_nan_or_inf(report):
    bad = _nan_inf(report)
    assert not bad, json.dumps({k: report["examples"].get(k) for k in bad}, indent=1)


def test_no_false_convergence(report):
    assert report["false_converged"] == 0, [r for r in report["fits"] if r.get("wrong")
                                            and r.get("converged")]
    assert not [r for r in report["fits"] if "error" in r]


def test_report_formats(report, tmp_path):
    text = stress.format_report(report, "microfit stress --quick")
    assert "## Summary" in text and "| fits with converged=True but wrong |" in text
    back = json.loads(json.dumps(report, default=stress.jsonable))
    assert back["nan_inf"] == report["nan_inf"] and len(back["fits"]) == len(report["fits"])
    assert back["checked"] == report["checked"]


def test_judge_flags_a_wrong_converged_fit():
    """The false-convergence rule itself: a converged result 10 SE off is wrong."""
    import microfit
    from microfit.fitting.result import FitResult

    model = microfit.Model()
    res = FitResult(model=model, params={"alpha": 0.2, "f0": np.array([0.5])},
                    stderr={"alpha": 0.001, "f0": np.array([0.01])},
                    covariance=np.diag([1e-6, 1e-4]), covariance_names=("alpha", "f0[0]"),
                    diagnostics=dict(converged=True, at_bound=[], n_samples=100, n_channels=1,
                                     n_free=2, residual_rms=0.02))
    wrong, reasons, worst, _ = stress.judge_fit(res, model, {"alpha": 0.19, "f0": [0.5]})
    assert wrong and worst == pytest.approx(10.0) and "alpha" in reasons[0]
    ok, _, _, _ = stress.judge_fit(res, model, {"alpha": 0.2005, "f0": [0.5]})
    assert not ok
    res.diagnostics["residual_rms"] = 0.2  # 10x the noise
    bad, reasons, _, _ = stress.judge_fit(res, model, {"alpha": 0.2, "f0": [0.5]})
    assert bad and "chi2" in reasons[0]


def test_main_writes_the_report(tmp_path, capsys):
    """Exit status 0 exactly when every count is zero (the LUT section passes its bar)."""
    out = tmp_path / "stress.md"
    rc = stress.main(["--quick", "--sections", "lut", "-o", str(out), "-q"])
    text = out.read_text()
    assert "microfit stress" in text and "**PASSED**" in text
    assert rc == 0
    assert capsys.readouterr().err == ""  # -q: nothing on stderr
    assert stress.main(["--quick", "--sections", "lut", "-o", str(out), "-q"]) == 2  # no --force
    assert "already exists" in capsys.readouterr().err and out.read_text() == text


@pytest.mark.parametrize("argv", [["--bogus"], ["--sections", "eval,nope"], ["--seed", "x"]])
def test_bad_use_is_one_line(argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        stress.main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and "usage" not in err, err


def test_an_output_in_a_missing_folder_is_refused_before_the_work(tmp_path, capsys):
    assert stress.main(["--quick", "-o", str(tmp_path / "no" / "r.md"), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "does not exist" in err


def test_no_other_failures(report):
    """Values below the horizon, negative values, non-unit samples, albedos outside [0, 1]
    (the Catmull-Rom overshoot the full grid found, now clamped) and fits that raised."""
    assert report["other_failures"] == 0, {k: v for k, v in report["failed"].items()
                                           if v} if "failed" in report else report
