"""Seconds since this program started: what "end to end" means in the CLI's output.

``time.perf_counter()`` read in ``main`` misses the interpreter's start and every import
(``import jax`` alone is about 1.4 s), which is time the user waits too. On Linux the
process start time is ``/proc/self/stat`` field 22 (clock ticks since boot, the clock of
``CLOCK_BOOTTIME``). That is the start of the *process*, which is not always the start of this
program: ``bash -c 'pip install ... && microfit fit ...'`` runs its last command by ``exec``,
in the shell's own process, so field 22 is when the shell started (the whole install). A
freshly forked program has waited for no child yet, while such a shell has (its earlier
commands), and the kernel keeps the children's accounting across ``exec``
(``getrusage(RUSAGE_CHILDREN)``, POSIX). So when, at this module's import, the process has
already reaped children, the program's start is estimated from this process's own clock
instead: now minus the CPU time the process has used (``CLOCK_PROCESS_CPUTIME_ID``; the
interpreter's start and the imports before this one are CPU-bound; a waiting shell uses none),
and :attr:`Elapsed.since` says so. Elsewhere the fallback is the time this module was
imported, an underestimate, also said.
"""

from __future__ import annotations

import os
import resource
import time
from contextlib import contextmanager
from typing import NamedTuple

__all__ = ["Elapsed", "measured_from", "since_start"]

_IMPORTED = time.perf_counter()
_IMPORTED_BOOT = time.clock_gettime(time.CLOCK_BOOTTIME) if hasattr(time, "CLOCK_BOOTTIME") else None
_CPU_AT_IMPORT = time.clock_gettime(time.CLOCK_PROCESS_CPUTIME_ID)
_CHILDREN = resource.getrusage(resource.RUSAGE_CHILDREN)
#: The process ran other programs (and waited for them) before this one: it was ``exec``-ed.
_EXECED = (_CHILDREN.ru_minflt + _CHILDREN.ru_majflt) > 0 or (
    _CHILDREN.ru_utime + _CHILDREN.ru_stime) > 0

#: The process whose start :func:`since_start` counts from: this one, or the client's while
#: ``microfit serve`` runs its request (the user has waited since the client started).
_FROM = ["self"]


class Elapsed(NamedTuple):
    """Elapsed wall time and what it is measured from.

    ``since`` is ``"process start"`` (the OS's record), ``"program start"`` (the process was
    a shell that ran other commands before ``exec``-ing this program: its start estimated by
    this process's CPU clock) or ``"cli import"`` (no OS record: an underestimate).
    """

    seconds: float
    since: str

    @property
    def from_process_start(self):
        """True where the figure counts the interpreter's start (not only from the import)."""
        return self.since != "cli import"


@contextmanager
def measured_from(pid):
    """Within the block, :func:`since_start` counts from the start of process ``pid``."""
    _FROM.append(int(pid))
    try:
        yield
    finally:
        _FROM.pop()


def _proc_start_ticks():
    with open(f"/proc/{_FROM[-1]}/stat") as f:
        stat = f.read()
    # Fields after the command name (which may hold spaces and parentheses): field 3 first.
    fields = stat[stat.rindex(")") + 2:].split()
    return int(fields[22 - 3])


def _fallback():
    return Elapsed(time.perf_counter() - _IMPORTED, "cli import")


def since_start():
    """Wall time since this program started (see the module docstring for how)."""
    if _IMPORTED_BOOT is None:
        return _fallback()
    now = time.clock_gettime(time.CLOCK_BOOTTIME)
    try:
        start = _proc_start_ticks() / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return _fallback()
    if now - start < 0:  # a clock that disagrees with the kernel's accounting: do not guess
        return _fallback()
    if _EXECED:  # the process start is the shell's: this program began ~ its CPU time ago
        return Elapsed(now - max(start, _IMPORTED_BOOT - _CPU_AT_IMPORT), "program start")
    return Elapsed(now - start, "process start")
