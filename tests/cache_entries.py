"""Entry files of the executable cache opened and forged as an attacker would (for the tests of
:mod:`microfit.cache`): the layout is :mod:`microfit.cache.store`'s public constants."""

from __future__ import annotations

import hashlib
import hmac
import json

from microfit.cache import store as entries


def read_entry(path):
    """``(header, payload)`` of an entry file (its tag not checked)."""
    blob = path.read_bytes()
    start = len(entries.MAGIC) + entries.HEADER_LEN_BYTES + entries.TAG_BYTES
    size = int.from_bytes(blob[len(entries.MAGIC):len(entries.MAGIC) + entries.HEADER_LEN_BYTES],
                          "little")
    return json.loads(blob[start:start + size]), blob[start + size:]


def write_entry(path, header, payload, secret, *, head=None):
    """Write an entry as the store would, tagged with ``secret`` (the folder's, or a forger's
    guess): the payload digests recomputed, so only the key and the tag can refuse it.
    ``head`` replaces the header's bytes verbatim."""
    if head is None:
        header = dict(header, payload_bytes=len(payload),
                      payload_sha256=hashlib.sha256(payload).hexdigest())
        head = json.dumps(header, sort_keys=True).encode()
    length = len(head).to_bytes(entries.HEADER_LEN_BYTES, "little")
    tag = hmac.new(secret, entries.MAGIC + length + head + payload, hashlib.sha256).digest()
    path.write_bytes(entries.MAGIC + length + tag + head + payload)


def folder_secret(folder):
    return (folder / entries.SECRET_NAME).read_bytes()
