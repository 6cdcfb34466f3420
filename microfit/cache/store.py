"""Entries of the executable cache on disk: the trust rule, the file format, reading, writing.

Trust (the ssh rule for ``~/.ssh``)
-----------------------------------
The cache folder (its real path) and its ``executables`` subfolder must be folders owned by
the current user and not writable by group or others, and no folder above them may let
another user swap them (owned by the user or root, not writable by others unless sticky); an entry must be a regular file owned
by the user, not writable by group or others, and at most :data:`ENTRY_MAX_BYTES`. What fails
the rule is refused with one line on stderr saying why (one line a run, however many entries
fail), and the program is compiled in memory instead (the fit itself runs). Nothing is followed through a symbolic link: entries are opened
with ``O_NOFOLLOW | O_NONBLOCK`` (a FIFO planted at an entry name neither hangs nor is read)
and checked with ``fstat`` on the open descriptor before a byte is read; the ``executables``
subfolder itself must not be a link. New folders get mode 0700 and entries 0600, whatever
the umask. An entry is written to a fresh temporary file (``O_EXCL | O_NOFOLLOW``) in the
folder and renamed over the entry name, which replaces a link there rather than writing
through it.

Authentication
--------------
An entry is ``magic | header length (8 bytes) | tag (32 bytes) | JSON header | payload``.
The header holds the entry's full configuration key (function, static configuration,
argument shapes, environment) and the payload's size and SHA-256; the tag is an
HMAC-SHA256 of everything else under the folder's secret (``secret.key``, 32 random bytes,
0600, made once). On load the tag is checked before the header is parsed, then the header's
key must equal the key being looked up and its name the digest of that key. So an entry
moved to another configuration's name, or one whose header was rewritten (a ``--loss
relative`` program planted under the ``--loss log`` key), is not run: nobody without the
secret can make a tag that verifies. What this does not protect against: someone who can
already write as the user (they can read the secret, and could edit microfit itself).
"""

from __future__ import annotations

import errno
import hashlib
import hmac
import json
import os
import secrets
import stat
import sys
from pathlib import Path
from typing import NamedTuple

__all__ = ["ENTRY_FORMAT", "ENTRY_MAX_BYTES", "Entry", "EntryStore", "open_store",
           "key_digest"]

#: Format tag of an entry; the first bytes of every entry file.
ENTRY_FORMAT = "microfit.executable/2"
MAGIC = (ENTRY_FORMAT + "\n").encode()
#: Length field of the JSON header (bytes, little endian).
HEADER_LEN_BYTES = 8
#: HMAC-SHA256 tag length.
TAG_BYTES = 32
#: A header larger than this is not a header of ours.
HEADER_MAX = 1 << 22
#: An entry larger than this is refused unread (executables of microfit are a few MB).
ENTRY_MAX_BYTES = 1 << 28
#: The folder's authentication secret.
SECRET_NAME = "secret.key"
SECRET_BYTES = 32

_O_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_O_NONBLOCK = getattr(os, "O_NONBLOCK", 0)
_O_CLOEXEC = getattr(os, "O_CLOEXEC", 0)

#: Refusals already reported by this process (each one line, once).
_SAID = set()


def warn_once(message):
    """One line on stderr, once per process per message."""
    if message not in _SAID:
        _SAID.add(message)
        sys.stderr.write(f"microfit: executable cache: {message}\n")
        sys.stderr.flush()


def key_digest(key):
    """SHA-256 of an entry key's canonical JSON (the entry's file name)."""
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


class Entry(NamedTuple):
    """An authenticated entry: its header and the executable's bytes."""

    header: dict
    payload: bytes


def _untrusted(st, what, folder):
    """Why ``st`` (an ``lstat``/``fstat`` result) fails the trust rule, or None."""
    kind_ok = stat.S_ISDIR(st.st_mode) if folder else stat.S_ISREG(st.st_mode)
    if not kind_ok:
        return f"{what} is not a {'folder' if folder else 'regular file'}"
    if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
        return f"{what} is owned by uid {st.st_uid}, not by this user (uid {os.geteuid()})"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return (f"{what} is writable by group or others (mode {stat.S_IMODE(st.st_mode):04o};"
                " chmod go-w)")
    return None


def _unsafe_parent(real):
    """Why a folder above the cache folder ``real`` would let someone else swap it, or None.

    Every parent must be owned by the user or by root, and not writable by group or others
    unless it is sticky (``/tmp``: nobody renames another user's entries there).
    """
    for parent in real.parents:
        st = os.stat(parent)
        if hasattr(os, "geteuid") and st.st_uid not in (0, os.geteuid()):
            return f"folder {parent} above the cache is owned by uid {st.st_uid}"
        if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not st.st_mode & stat.S_ISVTX:
            return (f"folder {parent} above the cache is writable by group or others and not "
                    f"sticky (mode {stat.S_IMODE(st.st_mode):04o})")
    return None


def _make_private_folder(path):
    """Create ``path`` with mode 0700 (whatever the umask) unless it exists."""
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        return
    os.chmod(path, 0o700, follow_symlinks=False)


def open_store(root):
    """The trusted :class:`EntryStore` below the cache folder ``root``, or None (said why).

    ``root`` and its parents are created if missing (``root`` with mode 0700).
    """
    root = Path(root)
    try:
        if not root.exists():
            root.parent.mkdir(parents=True, exist_ok=True)
            _make_private_folder(root)
        real = Path(os.path.realpath(root))
        why = _untrusted(os.stat(real), f"folder {real}", folder=True) or _unsafe_parent(real)
        if why is None:
            folder = real / "executables"
            _make_private_folder(folder)
            why = _untrusted(os.lstat(folder), f"folder {folder}", folder=True)
    except OSError as exc:
        warn_once(f"{root}: {exc.strerror or exc}; compiling in memory")
        return None
    if why is not None:
        warn_once(f"refused: {why}; compiling in memory")
        return None
    return EntryStore(folder)


class EntryStore:
    """A trusted folder of entries (see the module notes); made by :func:`open_store`."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self._secret = None
        self._refused = False

    def _refuse(self, message):
        """Say the first refusal of this store (one line a run, however many entries)."""
        if not self._refused:
            self._refused = True
            warn_once(f"refused: {message}; compiling in memory (further refusals not shown)")

    def path(self, key):
        return self.folder / (key_digest(key) + ".xla")

    # ------------------------------------------------------------------ raw files
    def _read_file(self, path, limit):
        """Bytes of the trusted regular file ``path`` (no link followed, no FIFO waited on),
        or None: absent (quietly) or refused (one line)."""
        try:
            fd = os.open(path, os.O_RDONLY | _O_NOFOLLOW | _O_NONBLOCK | _O_CLOEXEC)
        except FileNotFoundError:
            return None
        except OSError as exc:
            self._refuse(f"{path} is a symbolic link" if exc.errno == errno.ELOOP
                         else f"{path}: {exc.strerror}")
            return None
        try:
            st = os.fstat(fd)
            why = _untrusted(st, f"entry {path}", folder=False)
            if why is None and st.st_size > limit:
                why = f"entry {path} is {st.st_size} bytes, more than {limit}"
            if why is not None:
                self._refuse(why)
                return None
            chunks, left = [], st.st_size + 1
            while left > 0:
                chunk = os.read(fd, min(left, 1 << 20))
                if not chunk:
                    break
                chunks.append(chunk)
                left -= len(chunk)
            data = b"".join(chunks)
            return data if len(data) <= limit else None
        except OSError:
            return None
        finally:
            os.close(fd)

    def _write_file(self, path, data, *, replace):
        """``data`` into ``path`` atomically, mode 0600, never through a link; ``replace``
        false: keep what is there (a hard link that fails if the name exists)."""
        tmp = self.folder / f".{path.name}.{secrets.token_hex(8)}.tmp"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _O_NOFOLLOW | _O_CLOEXEC,
                     0o600)
        try:
            try:
                os.fchmod(fd, 0o600)
                view = memoryview(data)
                while view:
                    view = view[os.write(fd, view):]
                os.fsync(fd)
            finally:
                os.close(fd)
            if replace:
                os.replace(tmp, path)  # renames over a link, never through it
            else:
                os.link(tmp, path, follow_symlinks=False)
        finally:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass

    # ------------------------------------------------------------------ the secret
    def secret(self):
        """The folder's HMAC key (made on first use), or None when it cannot be trusted."""
        if self._secret is None:
            path = self.folder / SECRET_NAME
            data = self._read_file(path, SECRET_BYTES)
            if data is None and not os.path.lexists(path):
                try:
                    self._write_file(path, secrets.token_bytes(SECRET_BYTES), replace=False)
                except FileExistsError:
                    pass  # another process made it first: use theirs
                except OSError:
                    return None
                data = self._read_file(path, SECRET_BYTES)
            if data is None or len(data) != SECRET_BYTES:
                return None
            self._secret = data
        return self._secret

    def _tag(self, secret, head, payload):
        mac = hmac.new(secret, MAGIC, hashlib.sha256)
        mac.update(len(head).to_bytes(HEADER_LEN_BYTES, "little"))
        mac.update(head)
        mac.update(payload)
        return mac.digest()

    # ------------------------------------------------------------------ entries
    def load(self, key):
        """The :class:`Entry` of ``key`` if one is there, trusted and authentic; else None."""
        secret = self.secret()
        if secret is None:
            return None
        blob = self._read_file(self.path(key), ENTRY_MAX_BYTES)
        if blob is None:
            return None
        start = len(MAGIC) + HEADER_LEN_BYTES + TAG_BYTES
        if len(blob) < start or not blob.startswith(MAGIC):
            return None
        size = int.from_bytes(blob[len(MAGIC):len(MAGIC) + HEADER_LEN_BYTES], "little")
        if size > HEADER_MAX or len(blob) < start + size:
            return None
        tag = blob[start - TAG_BYTES:start]
        head, payload = blob[start:start + size], blob[start + size:]
        if not hmac.compare_digest(tag, self._tag(secret, head, payload)):
            return None
        try:
            header = json.loads(head.decode())
        except (UnicodeDecodeError, ValueError, RecursionError):
            return None
        if (not isinstance(header, dict) or header.get("key") != key
                or header.get("key_sha256") != key_digest(key)
                or header.get("payload_bytes") != len(payload)
                or header.get("payload_sha256") != hashlib.sha256(payload).hexdigest()):
            return None
        return Entry(header, payload)

    def save(self, key, header, payload):
        """Store ``payload`` with ``header`` under ``key`` (replacing a stale entry); a
        read-only or full folder costs a compile next time, nothing more."""
        secret = self.secret()
        if secret is None:
            return
        header = dict(header, key=key, key_sha256=key_digest(key),
                      payload_bytes=len(payload),
                      payload_sha256=hashlib.sha256(payload).hexdigest())
        head = json.dumps(header, sort_keys=True).encode()
        blob = (MAGIC + len(head).to_bytes(HEADER_LEN_BYTES, "little")
                + self._tag(secret, head, payload) + head + payload)
        try:
            self._write_file(self.path(key), blob, replace=True)
        except OSError:
            pass
