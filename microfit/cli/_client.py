"""The ``microfit`` command's side of ``microfit serve``: hand the command line to a running
server of this very version and source, or say in one line why not and let it run in-process.

Imports no JAX and no numpy (only :mod:`microfit.cli._wire` and the standard library), so a
served command costs an interpreter start, a source digest and one round trip.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import time

from .. import __version__
from . import _wire
from ._wire import socket_path

__all__ = ["MODES", "as_server", "describe", "run_served", "socket_path", "start", "status",
           "stop"]

#: ``MICROFIT_SERVER``: unset or empty (use a running server), ``auto`` (start one on the
#: first call), ``off`` (always in-process).
MODES = ("", "auto", "off")

#: Seconds a cancelled request may take to clean up before the client stops waiting.
CANCEL_GRACE = 30.0

#: Whether this process is the server (:func:`as_server`).
_SERVER_PROCESS = {"on": False}


def as_server():
    """Mark this process as ``microfit serve``: from now on :func:`run_served` answers
    ``None``, so a command line it runs as a process's own (``microfit.cli.main()``, which
    then says when it compiles, as in-process) runs there instead of being sent to itself."""
    _SERVER_PROCESS["on"] = True


def _say(line):
    print(f"microfit: {line}", file=sys.stderr, flush=True)


def _connect():
    """A connection to the server, checked (folder, socket, peer); ``None`` when no socket
    file exists. Raises :class:`_wire.NotPrivate`, :class:`_wire.PeerRefused` or
    :class:`ConnectionError` (a socket that nobody listens on)."""
    path = socket_path()
    if not os.path.lexists(path):
        return None
    _wire.check_private(path.parent, kind="folder")
    _wire.check_private(path, kind="socket")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.connect(str(path))
        _wire.check_peer(sock)
    except BaseException:
        sock.close()
        raise
    return sock


def _ask(op):
    """Send ``op`` (``status``/``stop``) and return the answer, or ``None`` if none answers."""
    try:
        sock = _connect()
    except (OSError, _wire.NotPrivate, _wire.PeerRefused):
        return None
    if sock is None:
        return None
    with sock:
        sock.settimeout(10)
        try:
            _wire.send_message(sock, {"op": op})
            return _wire.recv_message(sock)[0]
        except (OSError, EOFError, ValueError):
            return None


def status():
    """The running server's status message, or ``None``."""
    return _ask("status")


def describe(answer):
    """One line about a server from its status message."""
    up = time.time() - float(answer.get("started", time.time()))
    return (f"microfit server pid {answer.get('pid')} on {answer.get('socket')}: microfit "
            f"{answer.get('version')} source {answer.get('source')}, up {up:.0f} s, "
            f"{answer.get('served')} requests served, "
            f"{'busy' if answer.get('busy') else 'idle'}, idle timeout "
            f"{answer.get('idle_timeout')} s")


def stop():
    """Stop the running server (waiting until its socket is gone); the line to print."""
    path = socket_path()
    answer = _ask("stop")
    if answer is None:
        if os.path.lexists(path):
            return _remove_stale(path)
        return "no microfit server is running"
    deadline = time.monotonic() + 60
    while os.path.lexists(path) and time.monotonic() < deadline:
        time.sleep(0.02)
    return f"microfit server pid {answer.get('pid')} stopped"


def _remove_stale(path):
    """Remove the socket of a crashed server (when no server holds the lock)."""
    import fcntl

    try:
        _wire.check_private(path.parent, kind="folder")
        lock = os.open(path.parent / "server.lock", os.O_RDWR | os.O_NOFOLLOW)
    except (OSError, _wire.NotPrivate) as err:
        return f"no microfit server answers at {path} (a crashed server's socket; left: {err})"
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return f"a microfit server holds {path.parent / 'server.lock'} but does not answer"
    else:
        os.unlink(path)
    finally:
        os.close(lock)
    return f"no microfit server answers at {path} (a crashed server's socket): removed it"


def start(*, idle_timeout=None):
    """Start a detached server and wait until it answers; the line to print.

    Raises :class:`microfit.cli._common.CLIError` when it does not come up.
    """
    import subprocess

    from ._common import CLIError

    answer = status()
    if answer is not None:
        return f"already running: {describe(answer)}"
    folder = socket_path().parent
    try:
        folder.mkdir(mode=0o700, exist_ok=True)
        _wire.check_private(folder, kind="folder")
    except OSError as err:
        raise CLIError(f"cannot create the server folder {folder}: {err.strerror}") from None
    except _wire.NotPrivate as err:
        raise CLIError(f"{err}; no server started") from None
    log_path = folder / "server.log"
    log = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_NOFOLLOW, 0o600)
    command = [sys.executable, "-m", "microfit.cli", "serve"]
    if idle_timeout is not None:
        command += ["--idle-timeout", str(idle_timeout)]
    try:
        child = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                 cwd="/", start_new_session=True)
    finally:
        os.close(log)
    deadline = time.monotonic() + _start_timeout()
    while time.monotonic() < deadline:
        answer = status()
        if answer is not None:
            return f"started: {describe(answer)} (log {log_path})"
        if child.poll() is not None:
            answer = status()  # another client's server won the lock: use that one
            if answer is not None:
                return f"already running: {describe(answer)}"
            raise CLIError(f"the server exited with status {child.returncode} before it "
                           f"answered; see {log_path}")
        time.sleep(0.05)
    raise CLIError(f"the server did not answer within {_start_timeout():.0f} s; see {log_path}")


def _start_timeout():
    from .serve import START_TIMEOUT

    return START_TIMEOUT


def run_served(argv, *, auto=False):
    """Run ``argv`` in the server: its exit status, or ``None`` to run it in-process (after
    one line on stderr saying why, unless simply no server is running; always in the
    server itself, :func:`as_server`)."""
    if _SERVER_PROCESS["on"]:
        return None
    try:
        sock = _connect()
        if sock is None and auto:
            start()
            sock = _connect()
    except (_wire.NotPrivate, _wire.PeerRefused) as err:
        _say(f"{err}; not using the server, running in-process")
        return None
    except OSError as err:  # a socket file that nobody listens on
        if not auto:
            _say(f"no server answers at {socket_path()} ({err.strerror or err}; a crashed "
                 f"server?); running in-process (microfit serve --stop removes it)")
            return None
        try:
            line = start()
            sock = _connect()
        except Exception as again:  # noqa: BLE001  -- any failure: in-process, one line
            _say(f"no server answers at {socket_path()} and none could be started "
                 f"({again}); running in-process")
            return None
        _say(f"the server at {socket_path()} did not answer (a crashed server?); {line}")
    except Exception as err:  # noqa: BLE001  -- e.g. a server that did not start
        _say(f"{err}; running in-process")
        return None
    if sock is None:
        return None
    with sock:
        return _request(sock, argv)


def _open_streams():
    """The standard streams this process has open (a closed one goes to /dev/null)."""
    streams = []
    for fd in (0, 1, 2):
        try:
            os.fstat(fd)
        except OSError:
            continue
        streams.append(fd)
    return streams


def _request(sock, argv):
    sock.settimeout(30)
    try:
        _wire.send_message(sock, {"op": "run",
                                  "identity": _wire.identity(__version__)._asdict()})
        answer = _wire.recv_message(sock)[0]
    except (OSError, EOFError, ValueError) as err:
        _say(f"the server at {socket_path()} did not answer ({err}); running in-process")
        return None
    if not answer.get("ok"):
        _say(f"the server (pid {answer.get('pid', '?')}) is not this microfit: "
             f"{answer.get('reason')}; running in-process (microfit serve --stop ends it)")
        return None
    mask = os.umask(0)
    os.umask(mask)
    streams = _open_streams()
    sys.stdout.flush()
    sys.stderr.flush()
    _wire.send_message(sock, {"argv": list(argv), "cwd": os.getcwd(), "env": dict(os.environ),
                              "umask": mask, "streams": streams}, fds=streams)
    sock.settimeout(None)
    try:
        return _wait(sock)
    except KeyboardInterrupt:
        return _cancel(sock)


def _wait(sock):
    try:
        answer = _wire.recv_message(sock)[0]
    except (OSError, EOFError, ValueError):
        _say("error: the server ended before it answered (status unknown; outputs are "
             "written atomically, so each is whole or absent); run the command again")
        return 2
    return int(answer.get("status", 2))


def _cancel(sock):
    """Ctrl-C: ask the server to interrupt the request and wait for it to clean up (a second
    Ctrl-C stops waiting)."""
    try:
        sock.sendall(b"c")
        sock.settimeout(CANCEL_GRACE)
        _wire.recv_message(sock)
    except (OSError, EOFError, ValueError, KeyboardInterrupt):
        pass
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    return 130
