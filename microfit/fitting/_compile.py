"""Ahead-of-time compilation cache for the fitting programs, in memory and on disk.

Every jitted program of :mod:`microfit.fitting` is called through :func:`call` (or fetched
with :func:`compiled`), so that compilations are counted (:data:`COMPILE_STATS`) and timed,
and a repeated configuration with the same argument shapes reuses its executable.

In memory, executables are kept per process. With :func:`enable_persistent_cache` (the CLI and
``microfit warmup`` call it; library users opt in), each new executable is also serialised to
the cache folder, so a later process loads it (milliseconds) instead of tracing, lowering and
compiling it again (seconds: JAX's own persistent cache only skips XLA's compile step).

An entry is one file: a magic line, a JSON header and the XLA executable's bytes. Its name is
the SHA-256 of its key: the function's qualified name, the static configuration (a stable
``repr``), the argument tree, shapes and dtypes, the x64 flag, jax/jaxlib versions, a digest of
microfit's own sources, the backend and the CPU (model and instruction-set flags). Nothing is
unpickled: the executable's Python wrapper (shardings, layouts, pytree definitions) is rebuilt
from the arguments in hand and the JSON header, and the bytes go to XLA only when the header's
key equals the current key exactly and the payload's SHA-256 matches. A stale, corrupt or
foreign entry is ignored and rebuilt (then overwritten); entries are written to a temporary
file and renamed (:mod:`microfit.io.atomic`), so concurrent processes never see a half file.

The executable's parts are read from jax's ``Compiled`` object, as
``jax.experimental.serialize_executable.serialize`` reads them; the key holds the jax version,
so an upgrade starts a fresh set of entries, and any failure to describe or rebuild an
executable falls back to compiling it (programs with effects, callbacks, several devices or
result nodes other than tuples, lists, dicts, None and NamedTuples stay in memory only).
The folder is trusted like any other file of the user's: an entry that passes the checks is
handed to XLA, which runs its code.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import re
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["COMPILE_STATS", "call", "compiled", "disable_persistent_cache",
           "enable_persistent_cache", "persistent_cache_dir"]

#: Ahead-of-time compiled executables, keyed by the static configuration and the shapes and
#: dtypes of the dynamic arguments.
_COMPILED = {}

#: Compilations (``count``, ``seconds``) and executables loaded from the persistent cache
#: (``loaded``, ``load_seconds``); tests count them, fits report them.
COMPILE_STATS = {"count": 0, "seconds": 0.0, "loaded": 0, "load_seconds": 0.0}

#: Format tag of a persistent entry; the first bytes of every entry file.
ENTRY_FORMAT = "microfit.executable/1"
_MAGIC = (ENTRY_FORMAT + "\n").encode()
#: Length field of the JSON header (bytes, little endian).
_HEADER_LEN_BYTES = 8
#: A header larger than this is not a header of ours.
_HEADER_MAX = 1 << 22

#: A custom call of an HLO module's text (LAPACK kernels are custom calls on CPU).
_CUSTOM_CALL = re.compile(r'custom_call_target="([^"]+)"')

#: Folder of the persistent cache (None: in memory only).
_STORE = {"dir": None}


# ---------------------------------------------------------------------- the public API
def enable_persistent_cache(path=None):
    """Keep compiled executables on disk, so a later process does not trace them again.

    Parameters
    ----------
    path : str or Path, optional
        The cache folder; default ``$MICROFIT_CACHE_DIR``, else ``$XDG_CACHE_HOME/microfit``
        (``~/.cache/microfit``). Executables go to its ``executables`` subfolder.

    Returns
    -------
    Path or None
        The executables folder, or None when it cannot be created (the cache then stays in
        memory; nothing fails).
    """
    if path is None:
        path = os.environ.get("MICROFIT_CACHE_DIR") or os.path.join(
            os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "microfit")
    folder = Path(path) / "executables"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    _STORE["dir"] = folder
    return folder


def disable_persistent_cache():
    """Back to the in-memory cache only (the default)."""
    _STORE["dir"] = None


def persistent_cache_dir():
    """The executables folder in use, or None when the cache is in memory only."""
    return _STORE["dir"]


def compiled(jitted, static, *dynamic, cache=None, stats=None):
    """The ahead-of-time executable of ``jitted`` for ``static`` and the argument shapes.

    Cached per (function, static values, pytree structure, shapes, dtypes, x64 flag) in
    memory, and on disk once :func:`enable_persistent_cache` was called. Compilations are
    counted and timed in ``stats`` (default :data:`COMPILE_STATS`) under ``count`` and
    ``seconds``; executables loaded from disk under ``loaded`` and ``load_seconds``.

    Parameters
    ----------
    jitted : jax.jit-wrapped function
        Its static arguments are keyword-only (``static_argnames``).
    static : dict
        The static keyword arguments (hashable; their ``repr`` must be stable).
    *dynamic
        Example arguments (arrays or pytrees of arrays), the executable's signature.
    cache, stats : dict, optional
        Another in-memory cache and counter (the posterior keeps its own).
    """
    cache = _COMPILED if cache is None else cache
    stats = COMPILE_STATS if stats is None else stats
    leaves, treedef = jax.tree_util.tree_flatten(dynamic)
    x64 = bool(jax.config.jax_enable_x64)
    key = (
        jitted,
        tuple(sorted(static.items())),
        treedef,
        tuple((_aval_key(x), x64) for x in leaves),
    )
    executable = cache.get(key)
    if executable is None:
        executable = _persistent(jitted, static, dynamic, leaves, treedef, stats)
        cache[key] = executable
    return executable


def _aval_key(x):
    """Shape, dtype and weak type of an argument: attribute reads for arrays (``jnp.shape``
    plus ``jnp.result_type`` cost ~15 us a leaf, a fit's calls have ~100 leaves)."""
    if isinstance(x, (jax.Array, np.ndarray)):
        return x.shape, x.dtype, bool(getattr(x, "weak_type", False))
    return jnp.shape(x), jnp.result_type(x), None


def call(jitted, static, *dynamic):
    """Call ``jitted`` through the compile cache, so compile time is measured."""
    return compiled(jitted, static, *dynamic)(*dynamic)


# ---------------------------------------------------------------------- disk entries
def _persistent(jitted, static, dynamic, leaves, treedef, stats):
    """Load the executable from the cache folder, or compile it (and store it there)."""
    folder = _STORE["dir"]
    entry_key = path = None
    if folder is not None:
        avals = [jax.typeof(x) for x in leaves]
        entry_key = _entry_key(jitted, static, treedef, avals)
        if entry_key is not None:
            path = folder / (_digest(entry_key) + ".xla")
            t0 = time.perf_counter()
            executable = _load(path, entry_key, dynamic, avals)
            if executable is not None:
                stats["loaded"] = stats.get("loaded", 0) + 1
                stats["load_seconds"] = stats.get("load_seconds", 0.0) + time.perf_counter() - t0
                return executable
    t0 = time.perf_counter()
    executable = jitted.lower(*dynamic, **static).compile()
    stats["count"] += 1
    stats["seconds"] += time.perf_counter() - t0
    if path is not None:
        _store(path, entry_key, executable)
    return executable


def _digest(obj):
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def _entry_key(jitted, static, treedef, avals):
    """The JSON-able key of an entry, or None when the configuration has no stable repr."""
    statics = {}
    for name, value in sorted(static.items()):
        text = repr(value)
        if " at 0x" in text:  # an object's default repr names its address: not stable
            return None
        statics[name] = text
    return {
        "format": ENTRY_FORMAT,
        "function": f"{getattr(jitted, '__module__', '?')}.{getattr(jitted, '__qualname__', '?')}",
        "static": statics,
        "args": {"tree": str(treedef), "avals": [_aval_spec(a) for a in avals]},
        "x64": bool(jax.config.jax_enable_x64),
        "environment": _environment(),
    }


def _aval_spec(aval):
    return [list(aval.shape), str(aval.dtype), bool(getattr(aval, "weak_type", False))]


_ENVIRONMENT = {}


def _environment():
    """What an executable depends on besides its arguments (computed once per process)."""
    if not _ENVIRONMENT:
        import jaxlib

        device = jax.devices()[0]
        backend = device.client
        _ENVIRONMENT.update(
            jax=jax.__version__,
            jaxlib=jaxlib.__version__,
            python=platform.python_version(),
            platform=backend.platform,
            platform_version=backend.platform_version,
            device=device.device_kind,
            devices=len(jax.devices()),
            machine=platform.machine(),
            cpu=_cpu_identity(),
            xla_flags=os.environ.get("XLA_FLAGS", ""),
            matmul_precision=str(jax.config.jax_default_matmul_precision),
            microfit_sources=_source_digest(),
        )
    return _ENVIRONMENT


def _cpu_identity():
    """The CPU model and its instruction-set flags (XLA:CPU compiles for the host's)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    fields = {}
    for line in text.splitlines():
        name, sep, value = line.partition(":")
        name = name.strip()
        if sep and name in ("model name", "flags", "Features", "CPU part") and name not in fields:
            fields[name] = value.strip()
    flags = fields.pop("flags", fields.pop("Features", ""))
    return {**fields, "flags_sha256": hashlib.sha256(flags.encode()).hexdigest()}


def _source_digest():
    """SHA-256 of microfit's own Python sources: an edited program is a different program."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def _store(path, entry_key, executable):
    """Write ``executable`` to ``path`` (atomically); skip what cannot be serialised."""
    description = _describe(executable)
    if description is None:
        return
    payload, header = description
    header.update(key=entry_key, payload_bytes=len(payload),
                  payload_sha256=hashlib.sha256(payload).hexdigest())
    head = json.dumps(header, sort_keys=True).encode()
    blob = _MAGIC + len(head).to_bytes(_HEADER_LEN_BYTES, "little") + head + payload
    from ..io.atomic import atomic_write

    try:
        atomic_write(path, blob, force=True)
    except OSError:  # a read-only or full cache folder costs a compile, nothing more
        pass


def _describe(executable):
    """``(payload bytes, header dict)`` of a single-device executable, else None."""
    from jax.sharding import SingleDeviceSharding

    try:
        unloaded = executable._executable._unloaded_executable
        if (unloaded is None or executable._params.const_args or unloaded.mut is not None
                or unloaded.unordered_effects or unloaded.ordered_effects
                or unloaded.host_callbacks or unloaded.keepalive or unloaded.committed
                or len(unloaded.device_list) != 1):
            return None
        device = jax.devices()[0]
        for sharding in (*unloaded.input_shardings, *unloaded.output_shardings):
            if not (isinstance(sharding, SingleDeviceSharding)
                    and sharding.device_set == {device} and sharding.memory_kind == "device"):
                return None
        tree = _tree_spec(executable.out_tree)
        xla = unloaded.xla_executable
        targets = sorted({t for m in xla.hlo_modules()
                          for t in _CUSTOM_CALL.findall(m.to_string())})
        payload = xla.client.serialize_executable(xla)
    except (AttributeError, TypeError, ValueError, NotImplementedError, RuntimeError):
        return None
    if tree is None:
        return None
    return bytes(payload), {
        "name": unloaded.name,
        "kept": sorted(int(i) for i in unloaded.kept_var_idx),
        "out_tree": tree,
        "out_tree_str": str(executable.out_tree),
        "out_avals": [_aval_spec(a) for a in unloaded.output_avals],
        "custom_calls": targets,
    }


def _read(path, entry_key):
    """The header and payload of the entry at ``path``, if it is an intact entry of
    ``entry_key``; otherwise None."""
    try:
        blob = path.read_bytes()
    except OSError:
        return None
    start = len(_MAGIC) + _HEADER_LEN_BYTES
    if len(blob) < start or not blob.startswith(_MAGIC):
        return None
    size = int.from_bytes(blob[len(_MAGIC):start], "little")
    if size > _HEADER_MAX or len(blob) < start + size:
        return None
    try:
        header = json.loads(blob[start:start + size].decode())
    except (UnicodeDecodeError, ValueError):
        return None
    payload = blob[start + size:]
    if (not isinstance(header, dict) or header.get("key") != entry_key
            or header.get("payload_bytes") != len(payload)
            or header.get("payload_sha256") != hashlib.sha256(payload).hexdigest()):
        return None
    return header, payload


def _load(path, entry_key, dynamic, avals):
    """The executable stored at ``path`` rebuilt for ``dynamic``, or None (then recompiled)."""
    found = _read(path, entry_key)
    if found is None:
        return None
    header, payload = found
    try:
        return _rebuild(header, payload, dynamic, avals)
    except Exception:  # noqa: BLE001 -- any failure to rebuild means: compile it again
        return None


def _rebuild(header, payload, dynamic, avals):
    """A :class:`jax.stages.Compiled` from the XLA bytes and the JSON header.

    The Python side of the executable is what :func:`jax.jit` builds for a single-device
    program: a default-memory :class:`~jax.sharding.SingleDeviceSharding` per argument and
    result, XLA's own layouts, the argument tree of ``dynamic`` and the result tree of the
    header. Raises on anything that does not match.
    """
    from jax._src import core
    from jax._src.interpreters import pxla
    from jax._src.layout import Layout
    from jax._src.lib import xla_client as xc
    from jax._src.stages import ArgInfo
    from jax.sharding import SingleDeviceSharding

    out_tree = _tree_from_spec(header["out_tree"])
    if str(out_tree) != header["out_tree_str"]:
        raise ValueError("result tree differs")
    kept = [int(i) for i in header["kept"]]
    if any(i < 0 or i >= len(avals) for i in kept) or len(set(kept)) != len(kept):
        raise ValueError("kept arguments out of range")
    out_avals = [core.ShapedArray(tuple(shape), jnp.dtype(dtype), weak_type=bool(weak))
                 for shape, dtype, weak in header["out_avals"]]
    if len(out_avals) != out_tree.num_leaves:
        raise ValueError("result count differs")
    device = jax.devices()[0]
    backend = device.client
    devices = xc.DeviceList((device,))
    if backend.platform == "cpu" and any("lapack" in t for t in header["custom_calls"]):
        # LAPACK kernels (linalg custom calls) resolve their routines at the first linalg
        # lowering (importing scipy, ~0.3 s); a loaded program that calls them before any
        # lowering would jump to a null routine.
        from jax._src.lax import linalg

        linalg.initialize_lapack()
    xla_executable = backend.deserialize_executable(payload, executable_devices=devices)
    in_avals = [avals[i] for i in kept]
    in_shardings = [SingleDeviceSharding(device)] * len(in_avals)
    out_shardings = [SingleDeviceSharding(device)] * len(out_avals)
    # XLA's own layouts, as jit records them for a program without effects.
    in_layouts = [Layout.from_pjrt_layout(x) for x in xla_executable.get_parameter_layouts()]
    out_layouts = [Layout.from_pjrt_layout(x) for x in xla_executable.get_output_layouts()]
    if len(in_layouts) != len(in_avals) or len(out_layouts) != len(out_avals):
        raise ValueError("the executable's signature differs")
    unloaded = pxla.UnloadedMeshExecutable(
        xla_executable=xla_executable, device_list=devices, backend=backend,
        input_avals=in_avals, input_shardings=in_shardings, output_avals=out_avals,
        output_shardings=out_shardings, committed=False, name=str(header["name"]),
        unordered_effects=[], ordered_effects=[], keepalive=[], host_callbacks=[],
        kept_var_idx=set(kept), mut=None, xla_in_layouts=in_layouts,
        dispatch_in_layouts=pxla.get_dispatch_layouts(in_layouts, in_shardings, in_avals),
        xla_out_layouts=out_layouts, all_args_info=None, pgle_profiler=None)
    leaves, in_tree = jax.tree_util.tree_flatten((tuple(dynamic), {}))
    args_info = in_tree.unflatten([ArgInfo(a, False) for a in avals])
    return jax.stages.Compiled(unloaded.load(), [], args_info, out_tree)


# ---------------------------------------------------------------------- result trees
def _tree_spec(treedef):
    """A JSON description of a result tree, or None for node types it cannot describe.

    Leaves are ``"*"``; ``None``, tuples, lists, dicts (string keys) and NamedTuples (by
    module, name and fields) are nodes.
    """
    leaf = jax.tree_util.tree_structure(0)
    if treedef == leaf:
        return "*"
    node, children = treedef.node_data(), treedef.children()
    kind, aux = node
    specs = [_tree_spec(c) for c in children]
    if any(s is None for s in specs):
        return None
    if kind is type(None):
        return {"node": "none"}
    if kind is tuple:
        return {"node": "tuple", "children": specs}
    if kind is list:
        return {"node": "list", "children": specs}
    if kind is dict:
        if not all(isinstance(k, str) for k in aux):
            return None
        return {"node": "dict", "keys": list(aux), "children": specs}
    if isinstance(kind, type) and issubclass(kind, tuple) and hasattr(kind, "_fields"):
        return {"node": "namedtuple", "module": kind.__module__, "name": kind.__qualname__,
                "fields": list(kind._fields), "children": specs}
    return None


def _tree_from_spec(spec):
    """The tree of :func:`_tree_spec`; a NamedTuple class is looked up among the modules
    already imported (nothing is imported or executed for the cache file's sake)."""
    return jax.tree_util.tree_structure(_example(spec))


def _example(spec):
    """A pytree of the described structure with ``0`` leaves."""
    if spec == "*":
        return 0
    node = spec["node"]
    if node == "none":
        return None
    children = [_example(c) for c in spec["children"]]
    if node == "tuple":
        return tuple(children)
    if node == "list":
        return children
    if node == "dict":
        if len(spec["keys"]) != len(children):
            raise ValueError("dict keys and children differ in number")
        return dict(zip(spec["keys"], children))
    if node == "namedtuple":
        cls = sys.modules[spec["module"]]
        for part in spec["name"].split("."):
            cls = getattr(cls, part)
        if not (isinstance(cls, type) and issubclass(cls, tuple)
                and list(getattr(cls, "_fields", ())) == spec["fields"]):
            raise ValueError(f"{spec['module']}.{spec['name']} is not the stored NamedTuple")
        return cls(*children)
    raise ValueError(f"unknown node {node!r}")
