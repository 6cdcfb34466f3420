"""Result trees of cached executables as JSON, and back (nothing imported or unpickled)."""

from __future__ import annotations

import sys

import jax

__all__ = ["tree_spec", "tree_from_spec"]

#: Nesting deeper than this is not a result tree of ours (and would exhaust the stack).
MAX_DEPTH = 64


def tree_spec(treedef):
    """A JSON description of a result tree, or None for node types it cannot describe.

    Leaves are ``"*"``; ``None``, tuples, lists, dicts (string keys) and NamedTuples (by
    module, name and fields) are nodes.
    """
    leaf = jax.tree_util.tree_structure(0)
    if treedef == leaf:
        return "*"
    node, children = treedef.node_data(), treedef.children()
    kind, aux = node
    specs = [tree_spec(c) for c in children]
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


def tree_from_spec(spec):
    """The tree of :func:`tree_spec`; a NamedTuple class is looked up among the modules
    already imported (nothing is imported or executed for the cache file's sake)."""
    return jax.tree_util.tree_structure(_example(spec, 0))


def _example(spec, depth):
    """A pytree of the described structure with ``0`` leaves."""
    if depth > MAX_DEPTH:
        raise ValueError("result tree nested too deeply")
    if spec == "*":
        return 0
    node = spec["node"]
    if node == "none":
        return None
    children = [_example(c, depth + 1) for c in spec["children"]]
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
