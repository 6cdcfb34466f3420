"""Seconds since this process started: what "end to end" means in the CLI's output.

``time.perf_counter()`` read in ``main`` misses the interpreter's start and every import
(``import jax`` alone is about 1.4 s), which is time the user waits too. On Linux the
process start time is ``/proc/self/stat`` field 22 (clock ticks since boot, the clock of
``CLOCK_BOOTTIME``); elsewhere the fallback is the time this module was imported, which is
an underestimate and is marked as such (:attr:`Elapsed.from_process_start` false).
"""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from typing import NamedTuple

__all__ = ["Elapsed", "measured_from", "since_start"]

_IMPORTED = time.perf_counter()

#: The process whose start :func:`since_start` counts from: this one, or the client's while
#: ``microfit serve`` runs its request (the user has waited since the client started).
_FROM = ["self"]


class Elapsed(NamedTuple):
    """Elapsed wall time and what it is measured from."""

    seconds: float
    from_process_start: bool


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


def since_start():
    """Wall time since the process started (Linux), else since this module was imported."""
    try:
        start = _proc_start_ticks() / os.sysconf("SC_CLK_TCK")
        seconds = time.clock_gettime(time.CLOCK_BOOTTIME) - start
    except (OSError, ValueError, IndexError, AttributeError):
        return Elapsed(time.perf_counter() - _IMPORTED, False)
    if seconds < 0:  # a clock that disagrees with the kernel's accounting: do not guess
        return Elapsed(time.perf_counter() - _IMPORTED, False)
    return Elapsed(seconds, True)
