"""``microfit serve [--detach | --status | --stop]``: one warm microfit process per user.

A ``microfit`` command costs about 1.4 s of interpreter and ``import jax`` before microfit runs
a line, and the programs it has traced die with the process. The server pays both once: it
imports JAX and microfit, then runs each client's command line in its own process, with the
client's working directory, environment, umask and standard streams (passed as file
descriptors), so the files, bytes and exit status are those of an in-process run. The answer
to the latency wall that Julia's DaemonMode.jl, mypy's dmypy, Gradle and Bazel give.

Requests run one at a time in the server's main thread, never in a forked child: a fork of a
process whose XLA thread pools are running deadlocks (measured: 5 of 5 children of a process
that had run one jitted function hung in their first JAX call). Between requests the server
restores its working directory, environment, umask, standard streams, ``sys.argv``, warning
filters, JAX's configuration, ``sys.path`` (and forgets what a request imported from a folder
it added there) and :mod:`tempfile`'s folder (chosen again from each request's ``TMPDIR``),
so one request cannot change another's. A client that is interrupted (Ctrl-C) or goes away cancels
its request: the command gets the ``KeyboardInterrupt`` an in-process run would get, and its
outputs, written atomically, are left as they were.

The socket, its folder and the checks on both are in :mod:`microfit.cli._wire`; the client
is :mod:`microfit.cli._client`.
"""

from __future__ import annotations

import argparse
import fcntl
import gc
import os
import queue
import signal
import socket
import sys
import threading
import time
import warnings
from dataclasses import dataclass, field

from ._common import CLIError, integer_option

#: Seconds without a request after which the server exits.
DEFAULT_IDLE = 900

#: Seconds between repeats of a cancelled request's interrupt (see :meth:`Server._watch`).
RESEND = 1.0

#: How long ``--detach`` (and ``MICROFIT_SERVER=auto``) wait for a new server to answer.
START_TIMEOUT = 120.0

EPILOG = """\
when to use it: many short microfit commands in a row (make rules, shell loops, a DCC plugin
calling the CLI per file). Each then skips the ~1.5 s of interpreter and JAX start-up and the
programs it traced stay loaded. One long fit gains nothing.

  microfit serve --detach          start one in the background (prints its pid)
  microfit fit scan.csv -o fit.json   served while it runs; in-process when none answers
  MICROFIT_SERVER=auto microfit fit ...   the first call starts one
  MICROFIT_SERVER=off microfit fit ...    never use one
  microfit serve --status / --stop

safety: a Unix socket in $XDG_RUNTIME_DIR/microfit (else /tmp/microfit-<uid>), folder 0700,
socket 0600, both checked to be yours; each side checks the other's uid (SO_PEERCRED); no
network socket. A client of another version or source, or with another start-up environment
(JAX_*, XLA_*, PYTHON*, LANG/LC_*, HOME, MICROFIT_CACHE_DIR), is refused and runs in-process
with one line on stderr, as does a client that finds a crashed server's socket. The server
exits after --idle-timeout seconds without a request and when its source files change.

exit status: 0 done (--status: a server answers); 1 --status: none answers; 2 bad options, a
folder or socket that is not private, or a server already running.
"""


def add_parser(sub):
    """Register ``microfit serve`` on the subparsers ``sub``."""
    p = sub.add_parser(
        "serve",
        help="keep one warm microfit process for your later commands (fast repeated calls)",
        description="Run a resident microfit server for this user: later microfit commands "
        "send it their command line and run in it, with the same output, files and exit "
        "status, without the interpreter and JAX start-up.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    what = p.add_mutually_exclusive_group()
    what.add_argument("--detach", action="store_true", help="start it in the background")
    what.add_argument("--status", action="store_true", help="say whether one runs, and its pid")
    what.add_argument("--stop", action="store_true", help="stop the running server")
    p.add_argument("--idle-timeout", type=integer_option(1), default=DEFAULT_IDLE,
                   metavar="SECONDS",
                   help=f"exit after this long without a request (default {DEFAULT_IDLE})")
    p.set_defaults(func=run)


def file_plan(args):
    """``microfit serve`` reads and writes no user file (its socket lives in the user's
    private runtime folder, checked by :mod:`microfit.cli._wire`): an empty plan."""
    from ..io.guard import check_plan

    return check_plan((), ())


def run(args):
    """``microfit serve``: the exit status."""
    from . import _client

    if args.status:
        answer = _client.status()
        if answer is None:
            print(f"no microfit server answers at {_client.socket_path()}")
            return 1
        print(_client.describe(answer))
        return 0
    if args.stop:
        print(_client.stop())
        return 0
    if args.detach:
        print(_client.start(idle_timeout=args.idle_timeout))
        return 0
    return Server(idle_timeout=args.idle_timeout).serve()


@dataclass
class _Request:
    """One accepted ``run`` request: its connection, message and the client's streams."""

    conn: socket.socket
    message: dict
    fds: list
    pid: int
    cancelled: threading.Event = field(default_factory=threading.Event)
    done: threading.Event = field(default_factory=threading.Event)


class _Cancel(KeyboardInterrupt):
    """Raised in the main thread when the running request's client cancels it."""


_STOP = object()


class Server:
    """The resident process: a listener thread that checks and queues requests, and the main
    thread that runs them one at a time (:meth:`serve`)."""

    def __init__(self, *, idle_timeout=DEFAULT_IDLE):
        self.idle_timeout = idle_timeout
        self.queue = queue.Queue()
        self.current = None
        self.in_request = False
        self.served = 0
        self.started = time.time()
        self.last = time.monotonic()
        self.saved_stderr = None

    # -- start-up -------------------------------------------------------------------------

    def _claim(self):
        """Make the private folder, take the one-server lock, bind the socket (0600)."""
        from . import _wire

        folder = _wire.runtime_folder()
        try:
            folder.mkdir(mode=0o700, parents=False, exist_ok=True)
        except OSError as err:
            raise CLIError(f"cannot create the server folder {folder}: {err.strerror}") from None
        try:
            _wire.check_private(folder, kind="folder")
        except _wire.NotPrivate as err:
            raise CLIError(f"{err}; the server will not use it") from None
        lock = os.open(folder / "server.lock", os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o600)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(lock)
            raise CLIError("a microfit server is already running for you "
                           "(microfit serve --status; --stop ends it)") from None
        path = _wire.socket_path()
        if os.path.lexists(path):  # a crashed server's socket: we hold the lock, none listens
            os.unlink(path)
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)
        try:
            listener.bind(str(path))
        finally:
            os.umask(old)
        os.chmod(path, 0o600)
        listener.listen(16)
        self.lock, self.listener, self.path = lock, listener, path

    def _warm(self):
        """The heavy imports and JAX's backend, once; JAX's configuration as a fresh process
        has it, restored after every request (:meth:`_restore_jax`): a command that sets
        ``jax_enable_x64`` leaves it set for itself only, as in its own process."""
        import importlib

        import jax

        jax.devices()
        self.jax_config = dict(jax.config.values)
        from . import COMMANDS

        for module in (*COMMANDS.values(), "microfit.fitting", "microfit.export"):
            importlib.import_module(module)

    def _restore_jax(self):
        import jax

        for name, value in self.jax_config.items():
            if jax.config.values.get(name) != value:
                jax.config.update(name, value)

    def serve(self):
        """Listen until stopped, idle for ``idle_timeout`` seconds, or the source changes."""
        from .. import __version__
        from . import _client, _wire

        self._claim()
        _client.as_server()
        self.identity = _wire.identity(__version__)
        try:
            self._warm()
            signal.signal(signal.SIGUSR1, self._on_cancel)
            threading.Thread(target=self._accept_loop, daemon=True).start()
            print(f"microfit server pid {os.getpid()} listening on {self.path} "
                  f"(idle timeout {self.idle_timeout} s)", flush=True)
            self._loop()
        finally:
            try:
                os.unlink(self.path)
            except OSError:
                pass
            self.listener.close()
            os.close(self.lock)
        return 0

    # -- the listener thread --------------------------------------------------------------

    def _accept_loop(self):
        while True:
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            try:
                self._accept(conn)
            except Exception as err:  # a client that misbehaves: close it, keep serving
                self._note(f"refused a connection: {err}")
                conn.close()

    def _accept(self, conn):
        from .. import __version__
        from . import _wire

        conn.settimeout(30)
        pid = _wire.check_peer(conn)
        hello, _ = _wire.recv_message(conn)
        op = hello.get("op")
        if op == "status":
            _wire.send_message(conn, self._status())
            conn.close()
        elif op == "stop":
            _wire.send_message(conn, {"ok": True, "pid": os.getpid()})
            conn.close()
            self.queue.put(_STOP)
        elif op == "run":
            mine = self.identity._asdict()
            if _wire.source_digest() != self.identity.source:
                _wire.send_message(conn, {"ok": False, "reason": "its source files changed "
                                          "since it started; it exits"})
                conn.close()
                self.queue.put(_STOP)
                return
            theirs = hello.get("identity")
            if theirs != mine:
                diff = ", ".join(f"{k} {mine[k]} (yours {(theirs or {}).get(k)})"
                                 for k in mine if (theirs or {}).get(k) != mine[k])
                _wire.send_message(conn, {"ok": False, "reason": f"it has {diff}",
                                          "pid": os.getpid(), "version": __version__})
                conn.close()
                return
            _wire.send_message(conn, {"ok": True, "pid": os.getpid()})
            message, fds = _wire.recv_message(conn, max_fds=3)
            conn.settimeout(None)
            request = _Request(conn, message, fds, pid)
            threading.Thread(target=self._watch, args=(request,), daemon=True).start()
            self.queue.put(request)
        else:
            raise ValueError(f"unknown operation {op!r}")

    def _watch(self, request):
        """Cancel ``request`` when its client sends ``c`` or goes away before the answer."""
        try:
            data = request.conn.recv(1)
        except OSError:
            data = b""
        if data not in (b"c", b""):
            return
        request.cancelled.set()
        # Until the request ends: an interrupt raised where Python ignores exceptions (a
        # garbage-collector callback, a __del__) is lost, so it is sent again.
        while not request.done.is_set():
            if self.current is request:
                signal.pthread_kill(threading.main_thread().ident, signal.SIGUSR1)
            request.done.wait(RESEND)

    def _status(self):
        return {"pid": os.getpid(), **self.identity._asdict(), "socket": str(self.path),
                "started": self.started, "served": self.served, "busy": self.current is not None,
                "queued": self.queue.qsize(), "idle_timeout": self.idle_timeout}

    def _note(self, line):
        os.write(self._log_fd(), f"microfit serve: {line}\n".encode())

    def _log_fd(self):
        """The server's own stderr, also while a request's streams are on 0, 1 and 2."""
        return self.saved_stderr if self.saved_stderr is not None else 2

    # -- the main thread ------------------------------------------------------------------

    def _on_cancel(self, signum, frame):
        if not (self.in_request and self.current is not None
                and self.current.cancelled.is_set()):
            return
        if frame is not None and any(frame.f_code is getattr(cb, "__code__", None)
                                     for cb in gc.callbacks):
            return  # an exception here would be ignored (and printed): wait for the resend
        raise _Cancel()

    def _loop(self):
        while True:
            left = self.idle_timeout - (time.monotonic() - self.last)
            try:
                item = self.queue.get(timeout=max(left, 0.0))
            except queue.Empty:
                self._note(f"idle for {self.idle_timeout} s; exiting")
                return
            if item is _STOP:
                self._note("stopped")
                return
            self._handle(item)
            self.last = time.monotonic()

    def _handle(self, request):
        from . import _wire

        message = request.message
        argv = [str(a) for a in message.get("argv", [])]
        status = 2
        started = time.monotonic()
        try:
            if request.cancelled.is_set():
                status = 130
            else:
                status = self._run(request, argv)
        finally:
            request.done.set()
            for fd in request.fds:
                os.close(fd)
            try:
                _wire.send_message(request.conn, {"status": status})
            except OSError:
                pass
            request.conn.close()
        self.served += 1
        self._note(f"pid {request.pid}: {' '.join(argv)[:200]} -> {status} "
                   f"({time.monotonic() - started:.3f} s)")

    def _run(self, request, argv):
        """Run ``argv`` as :func:`microfit.cli.main` would in the client's process: as the
        process's own command line (``sys.argv``, ``main()``), so that it says when it
        compiles exactly as the in-process run would (``main(argv)`` is a call from Python,
        silent); :func:`microfit.cli._client.as_server` keeps it from being sent on."""
        import tempfile

        from . import _clock, main

        message = request.message
        streams = dict(zip(message.get("streams", []), request.fds))
        saved = {fd: os.dup(fd) for fd in (0, 1, 2)}
        self.saved_stderr = saved[2]  # before the client's streams take 0, 1 and 2
        saved_env, saved_cwd = dict(os.environ), os.getcwd()
        saved_argv = sys.argv[:]
        saved_path, saved_modules, saved_tempdir = sys.path[:], set(sys.modules), tempfile.tempdir
        saved_mask = os.umask(0o077)
        null = os.open(os.devnull, os.O_RDWR)
        try:
            sys.stdout.flush()
            sys.stderr.flush()
            for fd in (0, 1, 2):
                os.dup2(streams.get(fd, null), fd)
            sys.stdout.reconfigure(line_buffering=os.isatty(1))
            os.umask(int(message.get("umask", 0o022)) & 0o777)
            os.environ.clear()
            os.environ.update({str(k): str(v) for k, v in message.get("env", {}).items()})
            sys.argv = ["microfit", *argv]
            tempfile.tempdir = None  # tempfile caches it: chosen from this TMPDIR, as anew
            try:
                os.chdir(message["cwd"])
            except (OSError, KeyError, TypeError) as err:
                print(f"microfit: error: cannot enter the working directory "
                      f"{message.get('cwd')!r}: {getattr(err, 'strerror', err)}", file=sys.stderr)
                return 2
            self.current = request
            try:
                with _clock.measured_from(request.pid), warnings.catch_warnings():
                    self.in_request = True
                    try:
                        if request.cancelled.is_set():  # cancelled before the flag was up
                            raise _Cancel()
                        status = main()  # sys.argv: the process's own command line
                    finally:
                        self.in_request = False
            except _Cancel:
                print("microfit: interrupted", file=sys.stderr)
                status = 130
            except SystemExit as exc:  # argparse, or a command that exits
                status = _exit_status(exc)
            except BaseException:  # a bug: the traceback an in-process run would print
                import traceback

                traceback.print_exc()
                status = 1
            finally:
                self.current = None
            return status if isinstance(status, int) else _exit_status(SystemExit(status))
        finally:
            self.in_request = False
            self.current = None
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            except OSError:
                pass
            for fd, copy in saved.items():
                os.dup2(copy, fd)
            self.saved_stderr = None
            for copy in saved.values():
                os.close(copy)
            os.close(null)
            sys.stdout.reconfigure(line_buffering=os.isatty(1))
            _forget_imports(saved_path, saved_modules)
            tempfile.tempdir = saved_tempdir
            os.chdir(saved_cwd)
            os.environ.clear()
            os.environ.update(saved_env)
            os.umask(saved_mask)
            sys.argv = saved_argv
            self._restore_jax()


def _forget_imports(saved_path, saved_modules):
    """Put ``sys.path`` back to ``saved_path`` and forget the modules a request imported
    from the folders it added there (``microfit bench --baseline DIR/FILE.py`` adds DIR), so
    that the next request imports its own, as a new process would."""
    added = tuple(os.path.join(os.path.abspath(p), "") for p in sys.path if p not in saved_path)
    if added:
        for name in set(sys.modules) - saved_modules:
            where = getattr(sys.modules.get(name), "__file__", None)
            if where and os.path.abspath(where).startswith(added):
                del sys.modules[name]
    sys.path[:] = saved_path


def _exit_status(exc):
    """The exit status Python gives ``SystemExit(exc.code)`` (a message goes to stderr)."""
    code = exc.code
    if code is None:
        return 0
    if isinstance(code, int):
        return code
    print(code, file=sys.stderr)
    return 1
