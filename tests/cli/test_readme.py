"""The README's API tour runs exactly as written, with every warning an error (a posterior
that does not converge warns, so the tour's settings must converge), so it never rots."""

import re
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_readme_api_tour_runs_as_written(monkeypatch, tmp_path):
    text = (ROOT / "README.md").read_text()
    code = re.findall(r"```python\n(.*?)```", text, re.S)[0]
    # Run in a scratch folder (the tour writes gold_fit.json) that sees the examples.
    (tmp_path / "examples").symlink_to(ROOT / "examples")
    monkeypatch.chdir(tmp_path)
    namespace = {}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        exec(compile(code, "README.md", "exec"), namespace)
    result = namespace["result"]
    assert result.converged
    assert abs(result.params["alpha"] - 0.09) < 5 * result.stderr["alpha"] + 1e-3
    assert namespace["again"].model == result.model
    assert namespace["post"].converged
    assert namespace["ranking"].best.name == "ggx"  # the gold table is GGX
    assert (tmp_path / "gold_fit.json").is_file()
