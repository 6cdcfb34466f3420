"""Check that the bundled example fits give the parameters of a baseline (refactor guard).

Fits the three bundled tables with the CLI, as the baselines were made::

    microfit fit examples/data/NAME.csv -o OUT --force --quiet [--anisotropic | --diffuse]

and compares every parameter with the baseline JSON of the same name in ``BASELINE_DIR``:
``|new - old| <= tol * stderr_old`` (default ``tol = 1e-3``; an exactly fixed or zero-error
entry must match to 1e-12 relative). Prints one line per table; exit status 1 on a mismatch.

Usage: ``python -m benchmarks.check_fit_baseline BASELINE_DIR [--tol 1e-3]``
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
#: The ``microfit`` command, run with this interpreter.
CLI = "import sys; from microfit.cli import main; sys.exit(main())"

#: The bundled tables and their CLI flags.
CASES = {
    "gold_goniometer": [],
    "brushed_aluminium_goniometer": ["--anisotropic"],
    "rough_plastic_random": ["--diffuse"],
}


def compare(old, new, tol):
    """``(worst |diff| / stderr, name)`` over the parameters of two fit documents."""
    worst = (0.0, None)
    for name, entry in old["parameters"].items():
        a = np.atleast_1d(np.asarray(entry["value"], float))
        b = np.atleast_1d(np.asarray(new["parameters"][name]["value"], float))
        se = np.atleast_1d(np.asarray(entry["stderr"] if entry["stderr"] is not None
                                      else np.nan, float))
        se = np.where(np.isfinite(se) & (se > 0), se, np.nan)
        ratio = np.where(np.isnan(se), np.where(np.abs(a - b) <= 1e-12 * np.abs(a), 0.0,
                                                np.inf), np.abs(a - b) / se)
        if float(np.max(ratio)) > worst[0]:
            worst = (float(np.max(ratio)), name)
    return worst


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("baseline_dir", type=Path)
    parser.add_argument("--tol", type=float, default=1e-3)
    args = parser.parse_args(argv)
    failed = False
    with tempfile.TemporaryDirectory() as tmp:
        for name, flags in CASES.items():
            out = Path(tmp) / f"{name}.json"
            cmd = [sys.executable, "-c", CLI, "fit",
                   str(ROOT / "examples" / "data" / f"{name}.csv"), "-o", str(out), "--force",
                   "--quiet", *flags]
            subprocess.run(cmd, check=True, cwd=ROOT)
            old = json.loads((args.baseline_dir / f"{name}.json").read_text())
            new = json.loads(out.read_text())
            ratio, worst = compare(old, new, args.tol)
            ok = ratio <= args.tol
            failed |= not ok
            print(f"{name}: max |diff| = {ratio:.3g} stderr ({worst}) "
                  f"{'ok' if ok else 'MISMATCH'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
