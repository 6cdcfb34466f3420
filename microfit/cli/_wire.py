"""What the ``microfit`` client and ``microfit serve`` agree on: where the socket lives, who may
use it, what identifies a server, and how a message is framed.

Imports only the standard library's light modules (no JAX, no numpy): the client runs this
before anything else. A message is a 4-byte big-endian length and that many bytes of UTF-8
JSON; the client's standard streams travel with the request as file descriptors
(``SCM_RIGHTS``), so the server writes the very bytes an in-process run would, to the very
files (a terminal stays a terminal).

Trust is by construction: the folder is the user's own (``$XDG_RUNTIME_DIR/microfit``, else
``/tmp/microfit-<uid>``), mode 0700, the socket 0600, neither a link nor another user's, and
each side checks the other's uid with ``SO_PEERCRED``; no network socket is ever opened.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import stat
import struct
import sys
from pathlib import Path
from typing import NamedTuple

__all__ = [
    "MAX_MESSAGE",
    "Identity",
    "NotPrivate",
    "PeerRefused",
    "check_private",
    "identity",
    "peer_uid",
    "recv_message",
    "runtime_folder",
    "send_message",
    "socket_path",
    "source_digest",
]

#: The largest message accepted (the environment of a request is the big part).
MAX_MESSAGE = 16 * 2**20

#: Environment variables read when the interpreter, JAX or XLA start (a warm server cannot
#: change them): a request whose values differ is refused. Prefixes end in ``_``.
STARTUP_ENV = ("PYTHON", "JAX_", "XLA_", "TF_", "CUDA_", "NVIDIA_", "OMP_", "LANG", "LC_",
               "MICROFIT_CACHE_DIR", "XDG_CACHE_HOME", "HOME")

#: The packages whose sources identify a server (a change to any file means a new server).
_PACKAGES = ("microfit", "data_synth")


class NotPrivate(Exception):
    """The runtime folder or socket is not the user's own and private (one line)."""


class PeerRefused(Exception):
    """The other end of the socket is another user's process."""


class Identity(NamedTuple):
    """What a client and a server must share for a request to be served."""

    version: str
    source: str
    python: str
    startup_env: str


def runtime_folder() -> Path:
    """The user's private folder for the socket: ``$XDG_RUNTIME_DIR/microfit`` (a folder
    the login session owns, mode 0700 by the XDG spec), else ``/tmp/microfit-<uid>``."""
    base = os.environ.get("XDG_RUNTIME_DIR")
    if base and os.path.isabs(base):
        return Path(base) / "microfit"
    return Path(f"/tmp/microfit-{os.getuid()}")


def socket_path() -> Path:
    """The server's socket in :func:`runtime_folder`."""
    return runtime_folder() / "server.sock"


def check_private(path: Path, *, kind: str) -> None:
    """Raise :class:`NotPrivate` unless ``path`` (not followed through a link) is a ``kind``
    (``"folder"`` or ``"socket"``) owned by this user that no one else may read or write."""
    info = os.lstat(path)
    want = stat.S_ISDIR if kind == "folder" else stat.S_ISSOCK
    if not want(info.st_mode):
        raise NotPrivate(f"{path} is not a {kind} (a link or another file type)")
    if info.st_uid != os.getuid():
        raise NotPrivate(f"{path} belongs to uid {info.st_uid}, not to you (uid {os.getuid()})")
    if info.st_mode & 0o077:
        raise NotPrivate(f"{path} has mode {stat.S_IMODE(info.st_mode):04o}; others may use it "
                         f"(want {'0700' if kind == 'folder' else '0600'})")


def peer_uid(sock: socket.socket) -> tuple[int, int]:
    """The (pid, uid) of the process at the other end of the Unix socket (``SO_PEERCRED``)."""
    raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    pid, uid, _gid = struct.unpack("3i", raw)
    return pid, uid


def check_peer(sock: socket.socket) -> int:
    """The peer's pid; :class:`PeerRefused` unless it runs as this user."""
    pid, uid = peer_uid(sock)
    if uid != os.getuid():
        raise PeerRefused(f"the process at the other end (pid {pid}) runs as uid {uid}")
    return pid


def source_digest() -> str:
    """SHA-256 (first 16 hex digits) over the path, size and modification time of every
    ``.py`` file of the microfit and data_synth packages found next to this file: the
    server's source. A stat per file, not a read (the client pays it on every call); an edit
    changes the size or the time, and a touch that changes neither byte only costs a restart.
    """
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    entries = []
    for package in _PACKAGES:
        for folder, dirs, files in os.walk(os.path.join(root, package)):
            dirs[:] = [d for d in dirs if d != "__pycache__"]
            for name in files:
                if name.endswith(".py"):
                    info = os.stat(os.path.join(folder, name))
                    entries.append((os.path.relpath(os.path.join(folder, name), root),
                                    info.st_size, info.st_mtime_ns))
    return hashlib.sha256(json.dumps(sorted(entries)).encode()).hexdigest()[:16]


def _startup_env(environ) -> str:
    items = sorted((k, v) for k, v in environ.items() if k.startswith(STARTUP_ENV))
    return hashlib.sha256(json.dumps(items).encode()).hexdigest()[:16]


def identity(version: str, environ=None) -> Identity:
    """This process's :class:`Identity` (``environ`` defaults to ``os.environ``)."""
    return Identity(version=version, source=source_digest(),
                    python=f"{sys.executable} {sys.version.split()[0]}",
                    startup_env=_startup_env(os.environ if environ is None else environ))


def send_message(sock: socket.socket, message: dict, fds=()) -> None:
    """Send one framed JSON message, with the file descriptors ``fds`` attached."""
    body = json.dumps(message).encode()
    data = struct.pack(">I", len(body)) + body
    if fds:
        socket.send_fds(sock, [data], list(fds))
    else:
        sock.sendall(data)


def _recv_exact(sock, n, fds, max_fds):
    chunks, got = [], 0
    while got < n:
        if max_fds and not fds:
            data, new_fds, _flags, _addr = socket.recv_fds(sock, n - got, max_fds)
            fds.extend(new_fds)
        else:
            data = sock.recv(n - got)
        if not data:
            raise EOFError("the other end closed the connection")
        chunks.append(data)
        got += len(data)
    return b"".join(chunks)


def recv_message(sock: socket.socket, max_fds: int = 0) -> tuple[dict, list]:
    """Receive one framed JSON message and the file descriptors that came with it."""
    fds: list = []
    (length,) = struct.unpack(">I", _recv_exact(sock, 4, fds, max_fds))
    if length > MAX_MESSAGE:
        raise EOFError(f"a message of {length} bytes (at most {MAX_MESSAGE})")
    body = _recv_exact(sock, length, fds, max_fds)
    message = json.loads(body.decode())
    if not isinstance(message, dict):
        raise EOFError("a message that is not a JSON object")
    return message, fds
