"""The one module of microfit that touches ``jax._src``: an executable's parts out and back in.

:func:`describe` reads a compiled single-device program's XLA executable and the Python-side
facts jit needs to run it again (its name, kept arguments, result tree and shapes), as
``jax.experimental.serialize_executable.serialize`` reads them, without pickle.
:func:`rebuild` makes a :class:`jax.stages.Compiled` from those parts. Both reach into jax's
private modules, whose layout changes between releases; they are gated on the jax versions
they were written and tested against (:data:`SUPPORTED_JAX`): outside that range
:func:`unsupported` names the reason and the cache stays in memory (nothing fails).
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp

from .trees import tree_from_spec, tree_spec

__all__ = ["SUPPORTED_JAX", "unsupported", "describe", "rebuild", "aval_spec"]

#: ``(lowest, below)``: jax versions whose private layout this module was tested against.
SUPPORTED_JAX = ((0, 7, 0), (0, 11, 0))

#: A custom call of an HLO module's text (LAPACK kernels are custom calls on CPU).
_CUSTOM_CALL = re.compile(r'custom_call_target="([^"]+)"')


def _version(text):
    parts = []
    for piece in text.split(".")[:3]:
        digits = re.match(r"\d+", piece)
        parts.append(int(digits.group()) if digits else 0)
    return tuple(parts + [0] * (3 - len(parts)))


def unsupported():
    """None when this jax can be used, else one line saying why not."""
    low, high = SUPPORTED_JAX
    if not low <= _version(jax.__version__) < high:
        shown = ".".join(map(str, low)), ".".join(map(str, high))
        return (f"jax {jax.__version__} is outside the versions the executable cache was "
                f"written for (>= {shown[0]}, < {shown[1]})")
    return None


def aval_spec(aval):
    """``[shape, dtype, weak_type]`` of an abstract value (JSON-able)."""
    return [list(aval.shape), str(aval.dtype), bool(getattr(aval, "weak_type", False))]


def describe(executable):
    """``(payload bytes, header dict)`` of a single-device executable, else None.

    None for what cannot be rebuilt from a JSON header: programs with effects, callbacks,
    constants, several devices, committed arguments or result nodes :func:`tree_spec` cannot
    name.
    """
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
        tree = tree_spec(executable.out_tree)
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
        "out_avals": [aval_spec(a) for a in unloaded.output_avals],
        "custom_calls": targets,
    }


def rebuild(header, payload, dynamic, avals):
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

    out_tree = tree_from_spec(header["out_tree"])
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
    _, in_tree = jax.tree_util.tree_flatten((tuple(dynamic), {}))
    args_info = in_tree.unflatten([ArgInfo(a, False) for a in avals])
    return jax.stages.Compiled(unloaded.load(), [], args_info, out_tree)
