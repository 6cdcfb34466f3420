"""The trust rule of the executable cache (:mod:`microfit.cache.store`), as a hostile user tries it.

Properties: a cache folder or entry that is not the user's own, or is writable by group or
others, is refused with one line on stderr and the program is compiled instead (proven by
compile/load counts); nothing is followed through a link (neither read nor written through);
a FIFO at an entry name does not hang; an oversized entry is not read; new folders are 0700
and entries 0600 whatever the umask; an entry moved to another configuration's name, or
planted there with its header rewritten (a ``relative``-loss program under the ``log`` key), is
not run. The suite runs as root (mode bits would not stop root), so ownership and mode are
tested by ``chmod``/``chown`` as the rule reads them, not by a permission error.
"""

from __future__ import annotations

import os
import threading
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from microfit import cache
from microfit.cache import programs, store as entries

from cache_entries import folder_secret, read_entry, write_entry

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

OTHER_UID = 54321


@partial(jax.jit, static_argnames=("loss",))
def loss_value(r, *, loss):
    """Two configurations of one function: the answer tells which program ran."""
    if loss == "log":
        return jnp.sum(jnp.log1p(r) ** 2)
    return jnp.sum(r ** 2)


R = np.linspace(0.1, 1.0, 5)
EXPECTED = {"log": float(np.sum(np.log1p(R) ** 2)), "relative": float(np.sum(R ** 2))}


@pytest.fixture
def root(tmp_path, monkeypatch):
    """A fresh cache root (not yet created) and a pinned environment key."""
    env = dict(programs.environment(), microfit_sources="test")
    monkeypatch.setattr(programs, "ENVIRONMENT", env)
    yield tmp_path / "cache"
    cache.disable_persistent_cache()


def _lookup(loss):
    """A lookup as a fresh process makes it: ``(value, stats)``."""
    stats = {"count": 0, "seconds": 0.0}
    ex = cache.compiled(loss_value, {"loss": loss}, jnp.asarray(R), cache={}, stats=stats)
    return float(ex(jnp.asarray(R))), stats


def _entry_of(folder, loss):
    """The entry file of ``loss`` (stored by a lookup first)."""
    before = set(folder.glob("*.xla"))
    _lookup(loss)
    (path,) = set(folder.glob("*.xla")) - before
    return path


def _one_line(capsys, *words):
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "executable cache" in line]
    assert len(lines) == 1, err
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


def test_new_folders_and_entries_are_private_whatever_the_umask(root):
    old = os.umask(0)
    try:
        folder = cache.enable_persistent_cache(root)
        path = _entry_of(folder, "log")
    finally:
        os.umask(old)
    for p, mode in ((root, 0o700), (folder, 0o700), (path, 0o600),
                    (folder / entries.SECRET_NAME, 0o600)):
        assert os.stat(p).st_mode & 0o777 == mode, p


@pytest.mark.parametrize("bits", [0o020, 0o002])
def test_folder_writable_by_others_refused(root, capsys, bits):
    root.mkdir(mode=0o700)
    os.chmod(root, 0o700 | bits)
    assert cache.enable_persistent_cache(root) is None
    _one_line(capsys, "writable by group or others", str(root))
    value, stats = _lookup("log")  # the fit still runs, compiled in memory
    assert stats["count"] == 1 and value == pytest.approx(EXPECTED["log"])
    assert not (root / "executables").exists()


def test_folder_of_another_user_refused(root, capsys):
    root.mkdir(mode=0o700)
    os.chown(root, OTHER_UID, OTHER_UID)
    assert cache.enable_persistent_cache(root) is None
    _one_line(capsys, f"uid {OTHER_UID}")


def test_executables_folder_as_a_link_refused(root, tmp_path, capsys):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir(mode=0o700)
    root.mkdir(mode=0o700)
    (root / "executables").symlink_to(elsewhere)
    assert cache.enable_persistent_cache(root) is None
    _one_line(capsys, "not a folder")


@pytest.mark.parametrize("change", ["group-writable", "other-writable", "other-owner"])
def test_untrusted_entry_refused_and_replaced(root, capsys, change):
    folder = cache.enable_persistent_cache(root)
    path = _entry_of(folder, "log")
    if change == "other-owner":
        os.chown(path, OTHER_UID, OTHER_UID)
    else:
        os.chmod(path, 0o620 if change == "group-writable" else 0o602)
    capsys.readouterr()
    value, stats = _lookup("log")
    assert stats["count"] == 1 and stats.get("loaded", 0) == 0
    assert value == pytest.approx(EXPECTED["log"])
    _one_line(capsys, str(path))
    st = os.lstat(path)  # rewritten as the user's own private file
    assert st.st_uid == os.geteuid() and st.st_mode & 0o777 == 0o600
    assert _lookup("log")[1]["loaded"] == 1


def test_entry_link_neither_followed_nor_written_through(root, tmp_path, capsys):
    folder = cache.enable_persistent_cache(root)
    path = _entry_of(folder, "log")
    victim = tmp_path / "victim.xla"
    victim.write_bytes(path.read_bytes())  # an intact entry, reachable only through a link
    path.unlink()
    path.symlink_to(victim)
    capsys.readouterr()
    value, stats = _lookup("log")
    assert stats["count"] == 1 and stats.get("loaded", 0) == 0  # not read through the link
    _one_line(capsys, "symbolic link")
    assert not path.is_symlink() and path.is_file()  # the link replaced, not written through
    assert victim.read_bytes() != b"" and victim.stat().st_nlink == 1
    assert value == pytest.approx(EXPECTED["log"])


def test_fifo_at_an_entry_name_does_not_hang(root):
    folder = cache.enable_persistent_cache(root)
    path = _entry_of(folder, "log")
    path.unlink()
    os.mkfifo(path, 0o600)
    result = {}
    worker = threading.Thread(target=lambda: result.update(out=_lookup("log")), daemon=True)
    worker.start()
    worker.join(timeout=120)
    assert not worker.is_alive(), "the lookup hangs on a FIFO"
    value, stats = result["out"]
    assert stats["count"] == 1 and value == pytest.approx(EXPECTED["log"])
    assert path.is_file()  # replaced by a regular entry


def test_oversized_entry_not_read(root, monkeypatch, capsys):
    folder = cache.enable_persistent_cache(root)
    path = _entry_of(folder, "log")
    monkeypatch.setattr(entries, "ENTRY_MAX_BYTES", path.stat().st_size - 1)
    capsys.readouterr()
    _, stats = _lookup("log")
    assert stats["count"] == 1
    _one_line(capsys, "bytes, more than")


def test_entry_moved_to_another_configuration_not_run(root):
    folder = cache.enable_persistent_cache(root)
    relative = _entry_of(folder, "relative")
    log = _entry_of(folder, "log")
    log.write_bytes(relative.read_bytes())  # the relative program under the log name
    value, stats = _lookup("log")
    assert stats["count"] == 1 and stats.get("loaded", 0) == 0
    assert value == pytest.approx(EXPECTED["log"])


@pytest.mark.parametrize("secret", ["guessed", "none"])
def test_planted_program_with_rewritten_header_not_run(root, secret):
    """The issue's case: the ``relative`` program planted under the ``log`` key with its
    header rewritten to the log key (payload digests consistent): only the folder's secret
    makes a tag that verifies, so the log lookup compiles its own program."""
    folder = cache.enable_persistent_cache(root)
    relative = _entry_of(folder, "relative")
    log = _entry_of(folder, "log")
    log_header, _ = read_entry(log)
    header, payload = read_entry(relative)
    header["key"], header["key_sha256"] = log_header["key"], log_header["key_sha256"]
    forged = os.urandom(32) if secret == "guessed" else b""
    write_entry(log, header, payload, forged)
    value, stats = _lookup("log")
    assert stats["count"] == 1 and stats.get("loaded", 0) == 0
    assert value == pytest.approx(EXPECTED["log"]) != EXPECTED["relative"]
    # and the same forgery with the folder's own secret is exactly what the store accepts:
    # the tag is what refused it, not some other difference.
    write_entry(log, header, payload, folder_secret(folder))
    value, stats = _lookup("log")
    assert stats["loaded"] == 1 and value == pytest.approx(EXPECTED["relative"])


def test_header_nested_deeply_is_not_parsed(root):
    """A tagged header of 100,000 nested lists: refused without a RecursionError."""
    folder = cache.enable_persistent_cache(root)
    path = _entry_of(folder, "log")
    head = ("[" * 100_000 + "]" * 100_000).encode()
    write_entry(path, None, b"", folder_secret(folder), head=head)
    _, stats = _lookup("log")
    assert stats["count"] == 1


def test_unsupported_jax_keeps_the_cache_in_memory(root, monkeypatch, capsys):
    """Outside the jax versions the private-API module was written for: one line, no store."""
    from microfit.cache import _jax_compat

    monkeypatch.setattr(_jax_compat, "SUPPORTED_JAX", ((0, 0, 0), (0, 0, 1)))
    assert cache.enable_persistent_cache(root) is None
    _one_line(capsys, f"jax {jax.__version__} is outside")
    assert not root.exists()


def test_many_refused_entries_are_one_line(root, capsys):
    """An old cache written under umask 000 (every entry 0666): one line, not one an entry."""
    folder = cache.enable_persistent_cache(root)
    paths = [_entry_of(folder, loss) for loss in ("log", "relative")]
    for path in paths:
        os.chmod(path, 0o666)
    capsys.readouterr()
    for loss in ("log", "relative"):
        assert _lookup(loss)[1]["count"] == 1
    _one_line(capsys, "further refusals not shown")


def test_cache_below_a_folder_others_can_write_refused(tmp_path, capsys):
    """A parent writable by others and not sticky would let them swap the cache folder."""
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)
    assert cache.enable_persistent_cache(shared / "cache") is None
    _one_line(capsys, "above the cache", "not sticky")
    os.chmod(shared, 0o1777)  # sticky, as /tmp is: fine
    assert cache.enable_persistent_cache(shared / "cache2") is not None
    cache.disable_persistent_cache()
