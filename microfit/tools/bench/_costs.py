"""What each model component costs ("skip what a scene doesn't need"), compile counts of
repeated fits, and the start-up time and optional imports of each entry point."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
import warnings

import numpy as np

from data_synth.noise import LogNormal
from microfit.frames import uniform_hemisphere

from ._matrix import NOISE_SIGMA, RGB, make_table

__all__ = ["OPTIONAL_PACKAGES", "IMPORT_PATHS", "skip_table", "compile_counts", "import_table"]

#: Packages ``import microfit`` must not load; the import table says which path loads them.
OPTIONAL_PACKAGES = ("emcee", "OpenEXR", "matplotlib", "colour")


def skip_table(n_eval=100_000, n_fit=2_000, repeats=7, fit_seeds=3, fit=True,
               log=lambda m: None):
    """Eval and fit cost of each component switched off/on (see the module docstring)."""
    import jax
    import jax.numpy as jnp

    from microfit.data import MeasurementTable
    from microfit.model import Model

    cases = [
        ("iso, RGB (baseline)", dict(), dict(alpha=0.1225, f0=RGB), None),
        ("aniso", dict(anisotropic=True),
         dict(alpha_x=0.36, alpha_y=0.0625, rotation=0.5, f0=RGB), None),
        ("diffuse on", dict(diffuse=True), dict(alpha=0.36, f0=RGB, diffuse_albedo=[0.1] * 3),
         None),
        ("multiscatter on", dict(multiscatter=True), dict(alpha=0.36, f0=RGB), None),
        ("fixed F0", dict(), dict(alpha=0.1225, f0=RGB), {"f0": RGB}),
        ("monochrome", dict(), dict(alpha=0.1225, f0=[0.64]), None),
    ]
    rng = np.random.default_rng(0)

    def hemi(k):
        return uniform_hemisphere(k, rng)

    wi, wo = jnp.asarray(hemi(n_eval)), jnp.asarray(hemi(n_eval))
    prepared = []
    for label, cfg, truth, fix in cases:
        model = Model(**cfg)
        p = model.params(**truth)
        jax.block_until_ready(model.eval(p, wi, wo))  # compile
        prepared.append((label, model, p))
    # Interleave the repeats so that load affects every case alike.
    times = {label: [] for label, _, _ in prepared}
    for _ in range(repeats):
        for label, model, p in prepared:
            t0 = time.perf_counter()
            jax.block_until_ready(model.eval(p, wi, wo))
            times[label].append(time.perf_counter() - t0)
    rows = []
    base_eval = statistics.median(times[cases[0][0]])
    for (label, cfg, truth, fix), (_, model, _) in zip(cases, prepared):
        ev = statistics.median(times[label])
        row = dict(case=label, eval_ms=ev * 1e3, eval_ratio=ev / base_eval)
        rows.append(row)
    if fit:
        from microfit.fitting import fit as fit_table
        from microfit.cache import COMPILE_STATS

        fit_times = {}
        for label, cfg, truth, fix in cases:
            model = Model(**cfg)
            tables = []
            for seed in range(fit_seeds + 1):
                r = np.random.default_rng(seed)
                a, b = hemi(n_fit), hemi(n_fit)
                with jax.enable_x64(True):
                    f = np.asarray(model.eval(model.params(**truth, dtype=jnp.float64), a, b))
                y, _ = LogNormal(NOISE_SIGMA).apply(f, a, b, r)
                tables.append(MeasurementTable.from_arrays(a, b, y))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                c0 = COMPILE_STATS["count"]
                warm = fit_table(tables[0], model, fix=fix)
                compiles = COMPILE_STATS["count"] - c0
                ts = []
                for t in tables[1:]:
                    t0 = time.perf_counter()
                    fit_table(t, model, fix=fix)
                    ts.append(time.perf_counter() - t0)
            fit_times[label] = (statistics.median(ts), warm.diagnostics.compile_time_s,
                                compiles, warm.diagnostics.n_free)
            log(f"skip table fit {label}: {fit_times[label][0] * 1e3:.1f} ms")
        base_fit = fit_times[cases[0][0]][0]
        for row in rows:
            ft, cs, nc, nfree = fit_times[row["case"]]
            row.update(fit_ms=ft * 1e3, fit_ratio=ft / base_fit, fit_compile_s=cs,
                       fit_compiles=nc, n_free=nfree)
    return rows


def compile_counts(n=1_000, repeats=3):
    """COMPILE_STATS over repeated fits: the same configuration and shape, then a new shape."""
    from microfit.cache import COMPILE_STATS
    from microfit.model import Model

    model = Model()
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for k, size in enumerate([n] * repeats + [n + 1, n + 1]):
            from microfit.fitting import fit as fit_table

            table, _ = make_table("iso", size, 50 + k)
            c0, s0 = COMPILE_STATS["count"], COMPILE_STATS["seconds"]
            t0 = time.perf_counter()
            fit_table(table, model)
            out.append(dict(fit=k + 1, n=size, compilations=COMPILE_STATS["count"] - c0,
                            compile_s=COMPILE_STATS["seconds"] - s0,
                            wall_s=time.perf_counter() - t0))
    return out


#: The import paths timed by :func:`import_table`: label -> statement.
IMPORT_PATHS = {
    "import microfit": "import microfit",
    "import microfit + Model.eval": (
        "import microfit, jax.numpy as jnp; m = microfit.Model(); "
        "m.eval(m.params(alpha=0.1, f0=0.5), jnp.ones((1, 3)) / 3 ** 0.5, "
        "jnp.ones((1, 3)) / 3 ** 0.5).block_until_ready()"),
    "microfit fit --help (cli)": (
        "import microfit.cli as c\ntry:\n    c.main(['fit', '--help'])\nexcept SystemExit:\n"
        "    pass"),
    "import microfit.tools.stress": "import microfit.tools.stress",
    "import microfit.tools.bench": "import microfit.tools.bench",
    "import microfit.plot": "import microfit.plot",
    "import microfit.fitting.posterior": "import microfit.fitting.posterior",
}


def import_table(repeats=3, paths=None):
    """Wall time and optional packages imported, per path, in fresh subprocesses."""
    rows = []
    for label, code in IMPORT_PATHS.items():
        if paths is not None and label not in paths:
            continue
        script = (
            "import time, sys, json, contextlib, io\n"
            "t0 = time.perf_counter()\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            + "\n".join("    " + line for line in code.splitlines()) + "\n"
            "dt = time.perf_counter() - t0\n"
            f"mods = [m for m in {OPTIONAL_PACKAGES!r} if m in sys.modules]\n"
            "print(json.dumps({'s': dt, 'mods': mods}))\n")
        times, mods, err = [], [], ""
        for _ in range(repeats):
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-c", script], capture_output=True,
                                  text=True)
            total = time.perf_counter() - t0
            if proc.returncode != 0:
                err = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "failed"
                break
            out = json.loads(proc.stdout.strip().splitlines()[-1])
            times.append((out["s"], total))
            mods = out["mods"]
        rows.append(dict(path=label,
                         in_process_s=statistics.median(t[0] for t in times) if times else None,
                         process_s=statistics.median(t[1] for t in times) if times else None,
                         optional_imported=",".join(mods) or "none", error=err))
    return rows
