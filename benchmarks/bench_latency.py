"""End-to-end latency: what a user waits for, ``microfit fit`` against a numpy + scipy script.

Every figure is a process wall time (interpreter start, imports, reading, fitting, writing),
the median of ``--reps`` runs, microfit and ``scipy_script.py`` side by side in one run:

- warm ``microfit fit`` (the persistent cache filled by an earlier, untimed run) of a 10^3-row
  isotropic table and of a 10^4-row anisotropic table;
- a table of a new row count (10^3 + 1 rows) after the 10^3-row one: its compilations are
  counted (the JSON's ``fit.compiles``), not only timed;
- cold (an empty ``MICROFIT_CACHE_DIR``) for each model configuration;
- many tables of 10^3 - 10^4 rows: one ``microfit fit ... --out-dir`` against the script
  looped over the same files (one process per table, as a shell loop runs it), with the median
  parameter error of each against the truth;
- the CSV reader's share: ``MeasurementTable.read_csv`` of those tables in one process;
- a resident server (``microfit serve``, its own runtime folder): ``microfit fit`` as a user
  runs it against a warm server, 10^3 rows iso and 10^4 rows aniso, against the script;
  ``microfit --version`` (never served: answered without JAX); and the many tables again, as
  one ``microfit fit`` process per table, against the script as one process per table.

Writes ``benchmarks/results/latency.md`` (``--force`` to replace it; ``--out`` elsewhere).
``--quick`` runs one repetition, two cold configurations and 10 tables (minutes, not the
full figures); ``--served-only`` runs only the server section and replaces that section of
an existing ``--out``. Usage: ``python benchmarks/bench_latency.py [--quick] [--force]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SCRIPT = HERE / "scipy_script.py"
MICROFIT = [sys.executable, "-m", "microfit.cli", "fit"]

#: Cold-start configurations: (label, data-synth preset, microfit flags).
CONFIGURATIONS = [
    ("GGX iso", "gold", []),
    ("GGX aniso", "brushed-aluminium", ["--anisotropic"]),
    ("GGX iso + diffuse", "rough-plastic", ["--diffuse"]),
    ("Beckmann iso", "gold", ["--ndf", "beckmann"]),
    ("GGX iso, separable Smith", "gold", ["--masking", "smith-separable"]),
    ("GGX iso + multiscatter", "gold", ["--multiscatter"]),
    ("GGX iso, conductor Fresnel", "gold", ["--fresnel", "conductor"]),
]


def _table(folder, name, preset, rows, seed):
    """A synthetic CSV (random geometry, 2 % log-normal noise) and its truth."""
    from data_synth.generate import generate

    path = Path(folder) / f"{name}.csv"
    side = generate(preset, None, path, force=True, geometry="random", samples=rows,
                    noise="lognormal:sigma=0.02", seed=seed)
    return path, side["truth"]["params"]


def _wall(cmd, env):
    """Process wall time of ``cmd`` (seconds) and its completed process."""
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 1) or "Traceback" in proc.stderr:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed: {proc.stderr.strip()[-400:]}")
    return wall, proc


def _microfit(table, out, flags, env):
    wall, _ = _wall(MICROFIT + [str(table), "-o", str(out), "-f", "-q"] + flags, env)
    return wall, json.loads(Path(out).read_text())["fit"]


def _scipy(tables, flags, env):
    wall, proc = _wall([sys.executable, str(SCRIPT)] + [str(t) for t in tables] + flags, env)
    return wall, [json.loads(line)["x"] for line in proc.stdout.splitlines()]


def _median(values):
    return statistics.median(values)


def _env(cache):
    env = dict(os.environ, MICROFIT_CACHE_DIR=str(cache))
    env.pop("JAX_ENABLE_X64", None)
    return env


def warm_rows(work, cache, reps):
    """Warm single-table fits (10^3 iso, 10^4 aniso) and a new row count."""
    env = _env(cache)
    rows = []
    cases = [("10^3 rows, isotropic (gold)", "gold", 1000, []),
             ("10^4 rows, anisotropic (brushed aluminium)", "brushed-aluminium", 10000,
              ["--anisotropic"])]
    for label, preset, n, flags in cases:
        table, _ = _table(work, f"warm{n}", preset, n, seed=1)
        out = Path(work) / f"warm{n}.json"
        _microfit(table, out, flags, env)  # fills the cache (not timed)
        walls, fits = zip(*(_microfit(table, out, flags, env) for _ in range(reps)))
        scipy = [_scipy([table], flags, env)[0] for _ in range(reps)]
        rows.append((label, _median(walls), _median(scipy), fits[-1]["compiles"],
                     fits[-1]["end_to_end_s"]))
    table, _ = _table(work, "new1001", "gold", 1001, seed=2)
    wall, fit = _microfit(table, Path(work) / "new1001.json", [], env)
    scipy = _scipy([table], [], env)[0]
    rows.append(("10^3 + 1 rows after 10^3 (new row count)", wall, scipy, fit["compiles"],
                 fit["end_to_end_s"]))
    return rows


def cold_rows(work, configurations):
    """Each configuration in a process with an empty cache."""
    rows = []
    for label, preset, flags in configurations:
        table, _ = _table(work, f"cold-{preset}", preset, 1000, seed=3)
        with tempfile.TemporaryDirectory(prefix="microfit-cold-") as cache:
            wall, fit = _microfit(table, Path(work) / "cold.json", flags, _env(cache))
        rows.append((label, wall, fit["compiles"], fit["compile_time_s"]))
    return rows


def _alpha_error(x, truth):
    return abs(x - truth["alpha"]) / truth["alpha"]


def many_rows(work, cache, n_tables):
    """One ``--out-dir`` run against the script looped (one process per table)."""
    env = _env(cache)
    folder = Path(work) / "many"
    folder.mkdir()
    rng = np.random.default_rng(4)
    tables, truths = [], []
    for i, n in enumerate(rng.integers(1000, 10001, n_tables)):
        path, truth = _table(folder, f"t{i:03d}", "gold", int(n), seed=100 + i)
        tables.append(path)
        truths.append(truth)
    _microfit(tables[0], Path(work) / "prime.json", [], env)  # a warm cache, as the issue says
    out = Path(work) / "many-out"
    wall_mf, _ = _wall(MICROFIT + [str(folder), "--out-dir", str(out), "-f", "-q"], env)
    docs = [json.loads((out / f"{t.stem}.json").read_text()) for t in tables]
    err_mf = [_alpha_error(doc["parameters"]["alpha"]["value"], truth)
              for doc, truth in zip(docs, truths)]
    compiles = sum(doc["fit"]["compiles"] for doc in docs)
    wall_sp, err_sp = 0.0, []
    for table, truth in zip(tables, truths):
        wall, xs = _scipy([table], [], env)
        wall_sp += wall
        err_sp.append(_alpha_error(xs[0][0], truth))
    from microfit import MeasurementTable

    t0 = time.perf_counter()
    for table in tables:
        MeasurementTable.read_csv(table)
    read_s = time.perf_counter() - t0
    return {"n": n_tables, "microfit_s": wall_mf, "scipy_s": wall_sp, "compiles": compiles,
            "microfit_err": _median(err_mf), "scipy_err": _median(err_sp), "read_s": read_s}


SERVED_TITLE = "## A resident server (`microfit serve`)"


def _start_server(runtime, env):
    os.chmod(runtime, 0o700)
    env = dict(env, XDG_RUNTIME_DIR=str(runtime))
    env.pop("MICROFIT_SERVER", None)
    # A long idle timeout: a starved scipy loop between two requests must not outlive it.
    _wall([sys.executable, "-m", "microfit.cli", "serve", "--detach", "--idle-timeout", "7200"],
          env)
    status = _wall([sys.executable, "-m", "microfit.cli", "serve", "--status"], env)[1].stdout
    return env, int(status.split("pid ")[1].split()[0])


def _cpu(pid=None):
    """CPU seconds (user + system): of this process's finished children, or of ``pid``."""
    if pid is None:
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        return usage.ru_utime + usage.ru_stime
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except FileNotFoundError:
        raise RuntimeError(
            f"the benchmark's server (pid {pid}) exited: it stops when microfit's source files "
            "change or after its idle timeout; rerun on an unchanged tree") from None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Timed:
    """Wall and CPU seconds of one or more runs (client, and the server's share)."""

    def __init__(self, server=None):
        self.server, self.walls, self.cpus = server, [], []

    def run(self, fn, *args):
        c0, s0 = _cpu(), _cpu(self.server) if self.server else 0.0
        t0 = time.perf_counter()
        value = fn(*args)
        self.walls.append(time.perf_counter() - t0)
        self.cpus.append(_cpu() - c0 + ((_cpu(self.server) - s0) if self.server else 0.0))
        return value


def served_rows(work, cache, reps, n_tables):
    """``microfit fit`` processes answered by a warm server, against the script."""
    env, pid = _start_server(Path(tempfile.mkdtemp(prefix="rt-", dir=work)), _env(cache))
    rows = []
    try:
        floor = _Timed()
        for _ in range(reps):
            floor.run(_wall, [sys.executable, "-c", "pass"], env)
        version = _Timed()
        for _ in range(reps):
            version.run(_wall, [sys.executable, "-m", "microfit.cli", "--version"], env)
        rows.append(("`python -c pass` (the interpreter alone)", floor, None))
        rows.append(("`microfit --version` (no JAX, not served)", version, None))
        cases = [("10^3 rows, isotropic (gold)", "gold", 1000, []),
                 ("10^4 rows, anisotropic (brushed aluminium)", "brushed-aluminium", 10000,
                  ["--anisotropic"])]
        for label, preset, n, flags in cases:
            table, _ = _table(work, f"served{n}", preset, n, seed=1)
            out = Path(work) / f"served{n}.json"
            _microfit(table, out, flags, env)  # the server traces and compiles (not timed)
            mf, sp = _Timed(pid), _Timed()
            for _ in range(reps):
                mf.run(_microfit, table, out, flags, env)
                sp.run(_scipy, [table], flags, env)
            rows.append((f"`microfit fit`, {label}, served", mf, sp))
        folder = Path(work) / "served-many"
        folder.mkdir()
        rng = np.random.default_rng(4)
        tables, truths = [], []
        for i, n in enumerate(rng.integers(1000, 10001, n_tables)):
            path, truth = _table(folder, f"t{i:03d}", "gold", int(n), seed=100 + i)
            tables.append(path)
            truths.append(truth)
        _microfit(tables[0], Path(work) / "prime.json", [], env)
        mf, sp = _Timed(pid), _Timed()
        compiles, err_mf, err_sp = 0, [], []
        for table, truth in zip(tables, truths):
            out = Path(work) / "served-many-out.json"
            _wall_s, fit = mf.run(_microfit, table, out, [], env)
            compiles += fit["compiles"]
            doc = json.loads(out.read_text())
            err_mf.append(_alpha_error(doc["parameters"]["alpha"]["value"], truth))
            _wall_s, xs = sp.run(_scipy, [table], [], env)
            err_sp.append(_alpha_error(xs[0][0], truth))
        many = {"n": n_tables, "mf": mf, "sp": sp, "compiles": compiles,
                "microfit_err": _median(err_mf), "scipy_err": _median(err_sp)}
    finally:
        subprocess.run([sys.executable, "-m", "microfit.cli", "serve", "--stop"], env=env,
                       capture_output=True, timeout=120)
    return rows, many


def served_report(rows, many, args):
    lines = [SERVED_TITLE, "",
             f"`python benchmarks/bench_latency.py{' --served-only' if args.served_only else ''}"
             f" --reps {args.reps} --tables {many['n']}`, "
             f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {platform.node()}, "
             f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the end. Process "
             f"wall (the client as a user runs it: `python -m microfit.cli fit ...`, a server "
             f"started by `microfit serve --detach` and primed by one untimed fit of each "
             f"configuration), median of {args.reps}, microfit and `scipy_script.py` "
             f"alternating in one run; CPU = user + system of the client process plus the "
             f"server's during the request (the script: its process). {args.note}", "",
             "| run | microfit wall s | microfit CPU s | scipy script wall s | scipy CPU s |"
             " wall ratio | CPU ratio |", "|---|---|---|---|---|---|---|"]
    for label, mf, sp in rows:
        if sp is None:
            lines.append(f"| {label} | {_median(mf.walls):.3f} | {_median(mf.cpus):.3f} "
                         "| - | - | - | - |")
            continue
        w, c = _median(mf.walls), _median(mf.cpus)
        ws, cs = _median(sp.walls), _median(sp.cpus)
        lines.append(f"| {label} | {w:.3f} | {c:.3f} | {ws:.3f} | {cs:.3f} | {w / ws:.2f}x "
                     f"| {c / cs:.2f}x |")
    mf, sp = many["mf"], many["sp"]
    lines += ["", f"{many['n']} tables of 10^3 - 10^4 rows (gold, random geometry), one process "
              "per table for both (alternating):", "",
              "| | total wall s | total CPU s | median relative alpha error |",
              "|---|---|---|---|",
              f"| `microfit fit T -o T.json`, {many['n']} processes, served | "
              f"{sum(mf.walls):.2f} | {sum(mf.cpus):.2f} | {many['microfit_err']:.2e} |",
              f"| `scipy_script.py T`, {many['n']} processes | {sum(sp.walls):.2f} | "
              f"{sum(sp.cpus):.2f} | {many['scipy_err']:.2e} |", "",
              f"Speed-up {sum(sp.walls) / sum(mf.walls):.1f}x wall, "
              f"{sum(sp.cpus) / sum(mf.cpus):.1f}x CPU; programs the server compiled during "
              f"the {many['n']} fits: {many['compiles']} (row-count buckets it had not seen).",
              ""]
    return "\n".join(lines)


def _replace_section(text, title, section):
    """``text`` with the section headed ``title`` replaced by ``section`` (appended if new)."""
    start = text.find(title)
    if start < 0:
        return text.rstrip("\n") + "\n\n" + section
    end = text.find("\n## ", start + len(title))
    return text[:start] + section + ("" if end < 0 else text[end + 1:])


def report(warm, cold, many, args):
    lines = [
        "# End-to-end latency: `microfit fit` against a numpy + scipy script",
        "",
        f"`python benchmarks/bench_latency.py{' --quick' if args.quick else ''}`, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {platform.node()}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()}. Process wall times "
        f"(interpreter start to exit), median of {args.reps}. {args.note}",
        "",
        "## Warm (persistent cache filled by an earlier run)",
        "",
        "| run | microfit s | scipy script s | microfit compiles | microfit end to end (its own report) s |",
        "|---|---|---|---|---|",
    ]
    lines += [f"| {label} | {mf:.2f} | {sp:.2f} | {c} | {e2e:.2f} |"
              for label, mf, sp, c, e2e in warm]
    lines += ["", "## Cold (empty `MICROFIT_CACHE_DIR`), 10^3 rows, default solver", "",
              "| configuration | microfit s | compiles | compile s |", "|---|---|---|---|"]
    lines += [f"| {label} | {wall:.2f} | {c} | {cs:.2f} |" for label, wall, c, cs in cold]
    lines += ["", f"## {many['n']} tables of 10^3 - 10^4 rows (gold, random geometry)", "",
              "| | wall s | median relative alpha error |", "|---|---|---|",
              f"| `microfit fit DIR --out-dir OUT` (one process, warm cache) | "
              f"{many['microfit_s']:.2f} | {many['microfit_err']:.2e} |",
              f"| `scipy_script.py` looped (one process per table) | {many['scipy_s']:.2f} | "
              f"{many['scipy_err']:.2e} |",
              "",
              f"Reading the {many['n']} CSVs with `MeasurementTable.read_csv` in one process: "
              f"{many['read_s']:.2f} s ({100 * many['read_s'] / many['microfit_s']:.0f} % of "
              f"the microfit run). Programs compiled by the microfit run: {many['compiles']} "
              "(row counts not seen before).", ""]
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="1 repetition, 2 cold configurations, 10 tables")
    parser.add_argument("--reps", type=int, help="repetitions per figure (default 3; 1 quick)")
    parser.add_argument("--tables", type=int, help="tables of the many-table run (default 100)")
    parser.add_argument("--note", default="", help="a sentence for the report (e.g. the load)")
    parser.add_argument("--out", default=str(HERE / "results" / "latency.md"))
    parser.add_argument("-f", "--force", action="store_true", help="replace an existing --out")
    parser.add_argument("--served-only", action="store_true",
                        help="only the resident-server section (replaces it in --out)")
    args = parser.parse_args(argv)
    args.reps = args.reps or (1 if args.quick else 3)
    from microfit.io.atomic import check_target, atomic_write

    if args.served_only:
        n_tables = args.tables or (10 if args.quick else 100)
        with tempfile.TemporaryDirectory(prefix="microfit-latency-") as work:
            rows, many = served_rows(work, Path(work) / "cache", args.reps, n_tables)
        section = served_report(rows, many, args)
        old = Path(args.out).read_text() if Path(args.out).exists() else ""
        atomic_write(args.out, _replace_section(old, SERVED_TITLE, section), force=True)
        print(section)
        return
    check_target(args.out, force=args.force)  # before minutes of work
    configurations = CONFIGURATIONS[:2] if args.quick else CONFIGURATIONS
    with tempfile.TemporaryDirectory(prefix="microfit-latency-") as work:
        cache = Path(work) / "cache"
        warm = warm_rows(work, cache, args.reps)
        print(*warm, sep="\n")
        cold = cold_rows(work, configurations)
        print(*cold, sep="\n")
        many = many_rows(work, cache, args.tables or (10 if args.quick else 100))
        print(many)
        served, served_many = served_rows(work, cache, args.reps, many["n"])
        print(served, served_many)
    text = report(warm, cold, many, args) + "\n" + served_report(served, served_many, args)
    atomic_write(args.out, text, force=args.force)
    print(text)


if __name__ == "__main__":
    main()
