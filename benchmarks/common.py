"""What every benchmark shares: the results folder, the machine's description, the revision,
a timer reporting median wall and CPU time, markdown tables, and the one report writer.

Importing it changes no JAX setting (each benchmark states its own precision).
"""

from __future__ import annotations

import datetime
import os
import pathlib
import platform
import statistics
import subprocess
import time

from microfit.io.atomic import atomic_write

HERE = pathlib.Path(__file__).resolve().parent
#: Where the benchmarks' reports go (``results/NAME.md``).
RESULTS = HERE / "results"


def machine_info():
    """A one-paragraph description of the machine and the software versions."""
    import jax
    import numpy as np
    import optimistix
    import scipy

    cpu = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = os.getloadavg()
        load_s = f"load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1/5/15 min) at start"
    except OSError:
        load_s = "load unknown"
    return (
        f"{os.cpu_count()} CPU cores (nproc), {cpu}, {platform.system()} {platform.machine()}; "
        f"{load_s}; Python {platform.python_version()}, jax {jax.__version__} "
        f"({jax.devices()[0].platform}), optimistix {optimistix.__version__}, "
        f"numpy {np.__version__}, scipy {scipy.__version__}"
    )


def git_revision():
    """The short revision, and whether ``microfit/`` has uncommitted changes."""
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE.parent,
                             capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "microfit"], cwd=HERE.parent,
                               capture_output=True, text=True, check=True).stdout.strip()
        return rev + (" + uncommitted changes under microfit/" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


class Timing(float):
    """A median wall time in seconds, with the median CPU time as ``.cpu``."""

    def __new__(cls, wall, cpu):
        obj = super().__new__(cls, wall)
        obj.cpu = cpu
        return obj


def timed(fn, repeats, warm=1):
    """Median wall time (s) of ``fn()`` over ``repeats`` calls, after ``warm`` calls.

    ``fn`` must block until its result is ready (``jax.block_until_ready``). Returns a
    :class:`Timing`: the median wall time, carrying ``.cpu``, the median process CPU time (all
    threads), which a shared, overloaded machine inflates much less than the wall time.
    """
    for _ in range(warm):
        fn()
    times, cpu = [], []
    for _ in range(repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return Timing(statistics.median(times), statistics.median(cpu))


def markdown_table(header, rows):
    """A markdown table of ``rows`` under ``header``."""
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def write_result(name, title, command, sections, force=False, path=None):
    """Write ``results/NAME.md`` (or ``path``) atomically: the title, the command, the date,
    the revision, the machine, then ``sections`` (strings). An existing report is replaced
    only with ``force``. Returns the path."""
    now = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    text = [f"# {title}", "", f"Command: `{command}`  ", f"Date: {now}  ",
            f"Revision: {git_revision()}  ", f"Machine: {machine_info()}", ""]
    text += sections
    path = RESULTS / f"{name}.md" if path is None else pathlib.Path(path)
    atomic_write(path, "\n".join(text).rstrip() + "\n", force=force)
    return path
