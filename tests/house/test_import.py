"""`import microfit` stays light (no emcee, OpenEXR, matplotlib or colour), and the data
generator does not depend on the solver (`import data_synth` loads no fitting code).

Read from the suite's one import probe (``helpers.import_probe``: one fresh interpreter, the
modules recorded after each import step), not from a subprocess per question.
"""

from helpers import import_probe, loaded_packages

HEAVY = ("emcee", "OpenEXR", "matplotlib", "colour")
#: What `import data_synth` must not load: the solvers and microfit's fitting package.
SOLVER = ("optimistix", "lineax", "microfit.fitting", "microfit.io.fit_json")


def test_import_microfit_does_not_import_optional_packages():
    loaded = loaded_packages("microfit", HEAVY)
    assert loaded == [], f"import microfit pulled in: {loaded}"


def test_import_data_synth_does_not_import_the_solver():
    loaded = loaded_packages("data_synth", SOLVER + HEAVY)
    assert loaded == [], f"import data_synth pulled in: {loaded}"


def test_the_fitting_api_is_still_reachable_from_microfit():
    assert "api" not in import_probe()["errors"], import_probe()["errors"]["api"]
    assert "microfit.fitting" in import_probe()["api"]
