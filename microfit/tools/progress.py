"""Progress with ETA for the long-running harnesses: a tqdm bar on a terminal, else silence."""

from __future__ import annotations

import contextlib
import sys

__all__ = ["Progress"]


class Progress:
    """A progress bar over ``total`` tasks, shown on stderr only when it is a terminal.

    Parameters
    ----------
    total : int
        Number of tasks.
    desc : str
        The bar's label (e.g. ``"stress"``).
    quiet : bool
        Never show anything (``-q``).
    stream : file object, optional
        Where the bar goes (default ``sys.stderr``); nothing is shown unless it is a terminal.
    """

    def __init__(self, total, desc, *, quiet=False, stream=None):
        stream = sys.stderr if stream is None else stream
        self.enabled = not quiet and bool(getattr(stream, "isatty", lambda: False)())
        self._bar = None
        if self.enabled:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, file=stream, dynamic_ncols=True,
                             unit="task", leave=True)

    @contextlib.contextmanager
    def task(self, label):
        """A block that is one task: its label is shown while it runs, the bar advances after."""
        if self._bar is not None:
            self._bar.set_postfix_str(label)
        yield
        if self._bar is not None:
            self._bar.update(1)

    def write(self, message):
        """A line above the bar (nothing when the bar is not shown)."""
        if self._bar is not None:
            self._bar.write(message)

    def close(self):
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
