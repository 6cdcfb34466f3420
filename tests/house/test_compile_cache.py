"""The persistent executable cache of :mod:`microfit.cache`.

Properties: a stored executable is loaded (not compiled) by a later cache lookup and gives the
same answer; a truncated, bit-flipped, foreign-version or garbage entry is ignored, recompiled
and rewritten; what cannot be described without pickle is kept in memory only; two processes
filling one cache folder at once leave it intact. Proven by compile/load counts, never clocks.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from microfit import cache as _compile
from microfit.cache import programs, store as entries

from cache_entries import folder_secret, read_entry, write_entry

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


class Out(NamedTuple):
    value: object
    extra: object


@partial(jax.jit, static_argnames=("steps",))
def halve(x, args, *, steps):
    """A while loop (traced once), a dead argument (``args[1]``) and a NamedTuple result."""

    def body(carry):
        i, v = carry
        return i + 1, 0.5 * v + args[0]

    i, v = jax.lax.while_loop(lambda c: c[0] < steps, body, (0, x))
    return Out(v, {"count": i, "nothing": None, "pair": [v[0], None]})


@jax.jit
def solve(a, b):
    """A LAPACK custom call (its routines must be resolved before a loaded program runs)."""
    return jnp.linalg.solve(a, b)


@partial(jax.jit, static_argnames=("config",))
def scaled(x, *, config):
    return x * config.factor


class Unstable:
    """A static value whose ``repr`` names its address: not a key across processes."""

    factor = 2.0

    def __hash__(self):
        return 0

    def __eq__(self, other):
        return isinstance(other, Unstable)


@jax.tree_util.register_pytree_node_class
class Custom:
    def __init__(self, v):
        self.v = v

    def tree_flatten(self):
        return (self.v,), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*children)


@jax.jit
def custom_out(x):
    return Custom(2.0 * x)


def _args():
    return jnp.arange(1.0, 6.0), (jnp.asarray(2.0), jnp.zeros(3))


def _expected(steps=3):
    v = np.arange(1.0, 6.0)
    for _ in range(steps):
        v = 0.5 * v + 2.0
    return v


@pytest.fixture
def store(tmp_path, monkeypatch):
    """A fresh cache folder, and an environment key that other sessions' edits of the
    microfit sources cannot change during the test."""
    env = dict(programs.environment(), microfit_sources="test")
    monkeypatch.setattr(programs, "ENVIRONMENT", env)
    folder = _compile.enable_persistent_cache(tmp_path)
    yield folder
    _compile.disable_persistent_cache()


def _lookup(fn, static, *dynamic):
    """A lookup with an empty in-memory cache (what a new process does) and fresh counts."""
    stats = {"count": 0, "seconds": 0.0}
    executable = _compile.compiled(fn, static, *dynamic, cache={}, stats=stats)
    return executable, stats


def _entries(folder):
    return sorted(folder.glob("*.xla"))


def test_stored_then_loaded(store):
    x, args = _args()
    ex, stats = _lookup(halve, {"steps": 3}, x, args)
    assert stats["count"] == 1 and stats.get("loaded", 0) == 0
    assert len(_entries(store)) == 1
    again, stats = _lookup(halve, {"steps": 3}, x, args)
    assert stats["count"] == 0 and stats["loaded"] == 1
    out = again(x, args)
    assert isinstance(out, Out) and out.extra["nothing"] is None
    assert int(out.extra["count"]) == 3
    np.testing.assert_allclose(np.asarray(out.value), _expected())
    np.testing.assert_allclose(np.asarray(out.extra["pair"][0]), _expected()[0])
    assert jax.tree_util.tree_structure(out) == jax.tree_util.tree_structure(ex(x, args))


def test_key_separates_configurations(store):
    x, args = _args()
    _lookup(halve, {"steps": 3}, x, args)
    _, stats = _lookup(halve, {"steps": 4}, x, args)  # another static value
    assert stats["count"] == 1
    _, stats = _lookup(halve, {"steps": 3}, jnp.arange(7.0), args)  # another shape
    assert stats["count"] == 1
    ex, stats = _lookup(halve, {"steps": 4}, x, args)
    assert stats["loaded"] == 1
    np.testing.assert_allclose(np.asarray(ex(x, args).value), _expected(4))
    assert len(_entries(store)) == 3


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _flip_payload(path):
    blob = bytearray(path.read_bytes())
    blob[-100] ^= 0xFF
    path.write_bytes(bytes(blob))


def _flip_header(path):
    blob = bytearray(path.read_bytes())
    blob[len(entries.MAGIC) + entries.HEADER_LEN_BYTES + entries.TAG_BYTES + 5] ^= 0x01
    path.write_bytes(bytes(blob))


def _foreign_version(path):
    """An authentic entry (tagged with the folder's secret) whose key names another jax."""
    header, payload = read_entry(path)
    header["key"]["environment"]["jax"] = "0.0.1"
    write_entry(path, header, payload, folder_secret(path.parent))


def _garbage(path):
    path.write_bytes(b"\x80\x04not an entry at all" * 10)


def _empty(path):
    path.write_bytes(b"")


@pytest.mark.parametrize("damage", [_truncate, _flip_payload, _flip_header, _foreign_version,
                                    _garbage, _empty])
def test_damaged_entry_rebuilt(store, damage):
    x, args = _args()
    _lookup(halve, {"steps": 3}, x, args)
    (entry,) = _entries(store)
    damage(entry)
    ex, stats = _lookup(halve, {"steps": 3}, x, args)
    assert stats["count"] == 1 and stats.get("loaded", 0) == 0  # ignored, recompiled
    np.testing.assert_allclose(np.asarray(ex(x, args).value), _expected())
    _, stats = _lookup(halve, {"steps": 3}, x, args)  # and rewritten intact
    assert stats["loaded"] == 1


def test_unstable_static_and_custom_nodes_stay_in_memory(store):
    ex, stats = _lookup(scaled, {"config": Unstable()}, jnp.ones(3))
    assert stats["count"] == 1
    np.testing.assert_allclose(np.asarray(ex(jnp.ones(3))), 2.0)
    ex, stats = _lookup(custom_out, {}, jnp.ones(2))
    assert stats["count"] == 1
    assert isinstance(ex(jnp.ones(2)), Custom)
    assert _entries(store) == []
    _, stats = _lookup(custom_out, {}, jnp.ones(2))
    assert stats["count"] == 1  # compiled again: nothing was stored


def test_disabled_by_default(tmp_path):
    assert _compile.persistent_cache_dir() is None
    _, stats = _lookup(halve, {"steps": 2}, *_args())
    assert stats["count"] == 1 and not list(tmp_path.iterdir())


_WORKER = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    sys.path[:0] = {folders!r}  # this file's folder and tests/ (its helpers)
    import test_compile_cache as t
    from microfit import cache as _compile
    from microfit.cache import programs
    programs.ENVIRONMENT.update(programs.environment(), microfit_sources="test")
    _compile.enable_persistent_cache({root!r})
    x, args = t._args()
    a = np.array([[3.0, 1.0], [1.0, 2.0]]); b = np.array([1.0, 0.0])
    out = {{}}
    for steps in (2, 3, 4, 5):
        ex = _compile.compiled(t.halve, {{"steps": steps}}, x, args)
        out[steps] = np.asarray(ex(x, args).value).tolist()
    out["solve"] = np.asarray(_compile.call(t.solve, {{}}, jnp.asarray(a), jnp.asarray(b))).tolist()
    out["stats"] = {{k: _compile.COMPILE_STATS.get(k, 0) for k in ("count", "loaded")}}
    print(json.dumps(out))
""")


def test_concurrent_processes_then_fresh_process(store, tmp_path):
    """Two processes fill one folder at once; a third loads everything, LAPACK included."""
    import pathlib

    here = pathlib.Path(__file__).resolve().parent
    code = _WORKER.format(folders=[str(here), str(here.parent)], root=str(tmp_path))
    runs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = []
    for proc in runs:
        stdout, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, stderr[-2000:]
        results.append(json.loads(stdout.splitlines()[-1]))
    third = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           timeout=300)
    assert third.returncode == 0, third.stderr[-2000:]  # a crash here: LAPACK not resolved
    results.append(json.loads(third.stdout.splitlines()[-1]))
    expected_solve = np.linalg.solve([[3.0, 1.0], [1.0, 2.0]], [1.0, 0.0])
    for result in results:
        for steps in (2, 3, 4, 5):
            np.testing.assert_allclose(result[str(steps)], _expected(steps))
        np.testing.assert_allclose(result["solve"], expected_solve)
    assert results[2]["stats"] == {"count": 0, "loaded": 5}
    assert len(_entries(store)) == 5
    assert not [p for p in store.iterdir() if p.suffix == ".tmp"]  # no temporary left over


def test_compile_notice_is_told_of_compilations_only():
    """``compile_notice``: the hook hears each compilation (by the program's name), not a
    lookup served from memory, and nothing outside its block."""
    import jax
    import jax.numpy as jnp

    from microfit import cache

    @jax.jit
    def noticed_program(x):
        return x * 2.0

    heard, memory = [], {}
    stats = {"count": 0, "seconds": 0.0}
    with cache.compile_notice(heard.append):
        cache.compiled(noticed_program, {}, jnp.ones(3), cache=memory, stats=stats)
        cache.compiled(noticed_program, {}, jnp.ones(3), cache=memory, stats=stats)
    cache.compiled(noticed_program, {}, jnp.ones(4), cache=memory, stats=stats)
    assert heard == ["noticed_program"] and stats["count"] == 2


def test_program_table_keeps_the_most_recently_used_within_its_bound():
    """The in-memory table is bounded (each XLA:CPU executable holds memory mappings; an
    unbounded table crashed a long process at the kernel's map limit): the least recently
    used entry goes first, and a lookup counts as a use."""
    from microfit.cache import MAX_PROGRAMS, ProgramTable

    assert ProgramTable().limit == MAX_PROGRAMS
    table = ProgramTable(limit=2)
    table["a"], table["b"] = 1, 2
    assert table.get("a") == 1  # "a" is now the most recent
    table["c"] = 3
    assert list(table) == ["a", "c"]
    assert table.get("b") is None


def test_release_programs_forgets_what_was_compiled():
    """After :func:`release_programs` the same configuration is compiled again (and only then)."""
    from microfit.cache import COMPILE_STATS, compiled, release_programs

    fn = jax.jit(lambda x, *, k: x * k, static_argnames=("k",))
    before = COMPILE_STATS["count"]
    compiled(fn, {"k": 2}, jnp.ones(3))
    compiled(fn, {"k": 2}, jnp.ones(3))
    assert COMPILE_STATS["count"] == before + 1
    release_programs()
    compiled(fn, {"k": 2}, jnp.ones(3))
    assert COMPILE_STATS["count"] == before + 2
