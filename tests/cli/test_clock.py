""""End to end" counts from this program's start, not from a shell that ``exec``-ed it.

``bash -c 'pip install ... && microfit fit ...'`` runs its last command in the shell's own
process, so the OS's process start time is the shell's (the whole install was counted). The
clock module is loaded from its file (no JAX import: a few tens of ms), in a fresh interpreter.
"""

import subprocess
import sys
from pathlib import Path

CLOCK = Path(__file__).resolve().parents[2] / "microfit" / "cli" / "_clock.py"
PROBE = ("import importlib.util as u; s = u.spec_from_file_location('clock', %r); "
         "m = u.module_from_spec(s); s.loader.exec_module(m); e = m.since_start(); "
         "print(e.since, e.seconds)" % str(CLOCK))


def _probe(shell):
    run = subprocess.run(["bash", "-c", shell], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    since, seconds = run.stdout.split()[-3:-1], float(run.stdout.split()[-1])
    return " ".join(since), seconds


def test_exec_after_other_commands_does_not_count_them():
    """A shell that slept 2 s, then exec-ed the program: the program's time excludes the 2 s."""
    since, seconds = _probe(f"sleep 2 && exec {sys.executable} -c \"{PROBE}\"")
    assert since == "program start"
    assert 0 < seconds < 1.5  # an interpreter start: well under the shell's 2 s (loaded machine)


def test_a_fresh_process_counts_from_its_own_start():
    since, seconds = _probe(f"exec {sys.executable} -c \"{PROBE}\"")
    assert since == "process start"
    assert 0 < seconds < 1.5
