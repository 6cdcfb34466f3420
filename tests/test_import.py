"""`import microfit` stays light (no emcee, OpenEXR, matplotlib or colour), and the data
generator does not depend on the solver (`import data_synth` loads no fitting code)."""

import subprocess
import sys

HEAVY = ("emcee", "OpenEXR", "matplotlib", "colour")
#: What `import data_synth` must not load: the solvers and microfit's fitting package.
SOLVER = ("optimistix", "lineax", "microfit.fitting", "microfit.io.fit_json")


def _loaded_after(statement, prefixes):
    code = (
        f"import sys\n{statement}\n"
        f"prefixes = {prefixes!r}\n"
        "loaded = sorted(m for m in sys.modules\n"
        "                if any(m == p or m.startswith(p + '.') for p in prefixes))\n"
        "print(','.join(loaded))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_import_microfit_does_not_import_optional_packages():
    loaded = _loaded_after("import microfit", HEAVY)
    assert loaded == "", f"import microfit pulled in: {loaded}"


def test_import_data_synth_does_not_import_the_solver():
    loaded = _loaded_after("import data_synth", SOLVER + HEAVY)
    assert loaded == "", f"import data_synth pulled in: {loaded}"


def test_the_fitting_api_is_still_reachable_from_microfit():
    code = ("import microfit\n"
            "names = ('fit', 'fit_batch', 'FitResult', 'ConvergenceWarning', 'load_fit',\n"
            "         'Posterior', 'sample_posterior')\n"
            "assert all(callable(getattr(microfit, n)) for n in names)\n"
            "assert set(names) <= set(dir(microfit)) and set(names) <= set(microfit.__all__)\n"
            "from microfit import fit, load_fit\n"
            "import microfit.fitting\n"
            "assert microfit.fit is fit and callable(microfit.fit)\n")
    subprocess.run([sys.executable, "-c", code], check=True)
