"""The house rules, checked over the whole tree ([house] issue).

* No module reaches into another module's underscore names: neither ``from M import _name``
  nor ``alias._name`` on an imported module or object of microfit or data_synth, anywhere in
  ``microfit/``, ``data_synth/``, ``benchmarks/``, ``examples/``, ``scripts/`` and the tests
  (a test may reach into the private helpers of the module its file is named after). A
  private *module* (``fitting/_problem.py``) is the home of its package's internal API: its
  plain names may be used anywhere inside that package (next rule).
* No module imports another package's private module (``microfit.fitting._compile`` from
  ``microfit/maps/``, ``benchmarks/`` or a test): every import counts, inside functions too.
  A private module is the home of its own package's internal API; what another package needs
  gets a public face (the fitting engine's parts for benchmarks and tests:
  :mod:`microfit.fitting.internals`). A package's own tests are part of it: a test file named
  after the package (``test_cli.py``, ``test_cache_*.py``) may import its private modules, as
  one named after a module may import that module. Checked per importing area, so that the
  areas another issue is still reshaping are marked ``xfail(strict=True)`` with their owner.
* No import circle among microfit's modules (the graph of module-level imports, from the AST),
  and none among its packages (``microfit.fitting`` <-> ``microfit.maps``), where every import
  counts, inside functions too: a lazy import hides a circle from Python, not from a reader.
* No file in ``microfit/`` over :data:`MAX_LINES` lines without its reason stated in its module
  docstring (a line starting ``Length:``).
* The core package never imports the harnesses (``microfit.tools``) and ``import microfit``
  stays without them.
* A package is what its name reaches: ``microfit.export`` is the export package (callable as
  its ``export`` function), not a function of the same name hiding it.
* Every file the project writes has the mode of an ordinary file: 0644 under umask 022.
"""

from __future__ import annotations

import ast
import io
import json
import os
from pathlib import Path

import numpy as np
import pytest
from helpers import loaded_packages

ROOT = Path(__file__).resolve().parents[2]
TREES = ("microfit", "data_synth", "benchmarks", "examples", "scripts", "tests")
PACKAGES = ("microfit", "data_synth")

#: Reaches not fixed yet ("file: expression"), each marked with its owner. Empty is the goal.
ALLOWED_REACHES: set[str] = set()


# ----------------------------------------------------------------------------- the AST walk
def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def _python_files():
    for tree in TREES:
        base = ROOT / tree
        if base.is_dir():
            yield from sorted(p for p in base.rglob("*.py") if "__pycache__" not in p.parts)


def _resolve(path: Path, node: ast.ImportFrom) -> str:
    """The absolute module name of a ``from ... import`` (relative levels resolved)."""
    if node.level == 0:
        return node.module or ""
    package = _module_name(path).split(".")
    if not _is_package(path):
        package = package[:-1]
    base = package[: len(package) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


#: Folders whose modules are imported by their bare names (``import helpers``, ``chi2``).
SCRIPT_FOLDERS = ("tests", "benchmarks")


def _module_file(name: str) -> Path | None:
    """The file of a project module (microfit, data_synth, or a tests/benchmarks module)."""
    parts = name.split(".")
    if not parts or not parts[0]:
        return None
    if parts[0] not in PACKAGES:
        for folder in SCRIPT_FOLDERS:
            candidate = ROOT / folder / (parts[0] + ".py")
            if len(parts) == 1 and candidate.is_file():
                return candidate
        return None
    base = ROOT.joinpath(*parts)
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _inside(importer: str, package: str) -> bool:
    return importer == package or importer.startswith(package + ".")


def _project_name(name: str) -> bool:
    """Whether ``name`` (a module, or an object in one) belongs to this project."""
    return _module_file(name.split(".")[0]) is not None


def _test_may_reach(path: Path, module: str) -> bool:
    """A test file named after the module (``test_compile*.py`` for ``..._compile``), in any
    folder of ``tests/``."""
    if path.relative_to(ROOT).parts[0] != "tests":
        return False
    stem = path.stem.removeprefix("test_")
    last = module.split(".")[-1].lstrip("_")
    return bool(last) and stem.startswith(last)


def private_reaches(path: Path) -> list[str]:
    """Every reach into another module's underscore names in the file at ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    importer = _module_name(path)
    rel = path.relative_to(ROOT).as_posix()
    imported = {}  # local name -> absolute module (or module.object) it refers to
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.asname:
                    imported[alias.asname] = alias.name
                else:
                    imported[alias.name.split(".")[0]] = alias.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom):
            source = _resolve(path, node)
            for alias in node.names:
                target = f"{source}.{alias.name}"
                imported[alias.asname or alias.name] = target
                if not _is_private(alias.name) or _module_file(target) is not None:
                    continue  # a plain name, or a private module (an internal API's home)
                if _module_file(source) is None or _test_may_reach(path, source):
                    continue  # another project's names; a test of its own module
                found.append(f"{rel}: from {source} import {alias.name}")
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute) or not _is_private(node.attr):
            continue
        chain = []
        base = node.value
        while isinstance(base, ast.Attribute):
            chain.append(base.attr)
            base = base.value
        if not isinstance(base, ast.Name) or base.id not in imported:
            continue  # self._x, obj._x of local objects: the object's own business
        owner = ".".join([imported[base.id]] + chain[::-1])
        if _module_file(f"{owner}.{node.attr}") is not None:
            continue  # a private module: the home of an internal API
        if not _project_name(owner) or _test_may_reach(path, owner):
            continue  # another project's internals (jax, optimistix); a test of its module
        found.append(f"{rel}: {ast.unparse(node)}")
    return found


def test_no_module_reaches_into_another_modules_private_names():
    found = sorted({r for p in _python_files() for r in private_reaches(p)})
    unexpected = [r for r in found if r not in ALLOWED_REACHES]
    assert not unexpected, "private reach across modules:\n" + "\n".join(unexpected)
    stale = sorted(ALLOWED_REACHES - set(found))
    assert not stale, "fixed, remove from ALLOWED_REACHES:\n" + "\n".join(stale)


def test_the_reach_detector_finds_both_forms(tmp_path, monkeypatch):
    sample = ROOT / "tests" / "_house_sample.py"
    code = ("from microfit import model\nfrom microfit.io.merl import _error\n"
            "import microfit.ndf as ndf\nx = ndf._D\ny = model.Model._eval_geometry\n"
            "class A:\n    def f(self):\n        return self._x\n")
    monkeypatch.setattr(Path, "read_text", lambda self, encoding=None: code)
    found = private_reaches(sample)
    assert sorted(found) == sorted(["tests/_house_sample.py: from microfit.io.merl import _error",
                                    "tests/_house_sample.py: ndf._D",
                                    "tests/_house_sample.py: model.Model._eval_geometry"])


# ----------------------------------------------------------------------------- import graph
def _import_time_nodes(node):
    """The import statements that run when the module is imported (not inside functions)."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            continue
        if isinstance(child, (ast.Import, ast.ImportFrom)):
            yield child
        else:
            yield from _import_time_nodes(child)


def _module_level_imports(path: Path):
    """Absolute names imported at import time (module body, not inside functions)."""
    out = set()
    for node in _import_time_nodes(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
            continue
        source = _resolve(path, node)
        for alias in node.names:
            sub = f"{source}.{alias.name}"
            out.add(sub if _module_file(sub) is not None else source)
    return out


def import_graph(package="microfit"):
    graph = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        name = _module_name(path)
        targets = set()
        for target in _module_level_imports(path):
            while target and _module_file(target) is None:
                target = target.rpartition(".")[0]
            if target and target.startswith(package) and target != name:
                targets.add(target)
        graph[name] = targets
    return graph


def _cycles(graph):
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []
    counter = [0]

    def strong(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def test_no_import_circle_in_microfit():
    cycles = _cycles(import_graph())
    assert not cycles, "import circles (module-level imports):\n" + "\n".join(
        " <-> ".join(c) for c in cycles)


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


# ----------------------------------------------------------------------------- every import
def all_imports(path: Path) -> set[str]:
    """Absolute names of every import in the file, module level and inside functions."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            source = _resolve(path, node)
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                out.add(sub if _module_file(sub) is not None else source)
    return out


def _private_module(name: str) -> tuple[str, str] | None:
    """``(home package, private module)`` of a project name with a private segment
    (``microfit.fitting._compile.call`` -> ``("microfit.fitting", "microfit.fitting._compile")``)."""
    parts = name.split(".")
    if parts[0] not in PACKAGES:
        return None
    for k, part in enumerate(parts):
        if _is_private(part):
            return ".".join(parts[:k]), ".".join(parts[: k + 1])
    return None


def _area(path: Path) -> str:
    """The importing area: ``microfit.<package>`` (or ``microfit`` for the core modules),
    ``data_synth``, or a top folder (``benchmarks``, ``tests``, ``examples``, ``scripts``)."""
    parts = _module_name(path).split(".")
    if parts[0] == "microfit" and len(parts) > 1:
        sub = ROOT / "microfit" / parts[1]
        return f"microfit.{parts[1]}" if sub.is_dir() else "microfit"
    return parts[0]


def _package_test(path: Path, package: str) -> bool:
    """A test file named after the package (``test_cli.py``, ``test_cli_*.py`` for
    ``microfit.cli``), in any folder of ``tests/``: the package's own test, part of it."""
    if path.relative_to(ROOT).parts[0] != "tests":
        return False
    stem, last = path.stem.removeprefix("test_"), package.split(".")[-1]
    return stem == last or stem.startswith(last + "_")


def private_module_imports(path: Path) -> list[str]:
    """Every import of another package's private module in the file at ``path`` (a test may
    import the private modules of the package, or the private module, its file is named
    after)."""
    importer = _module_name(path)
    rel = path.relative_to(ROOT).as_posix()
    found = []
    for name in sorted(all_imports(path)):
        private = _private_module(name)
        if (private is None or _inside(importer, private[0]) or _package_test(path, private[0])
                or _test_may_reach(path, private[1])):
            continue
        found.append(f"{rel}: {private[1]}")
    return sorted(set(found))


AREAS = sorted({_area(p) for p in _python_files()})

#: Areas that import another package's private module today, with the issue that removes the
#: imports. Empty is the goal, and today's state: benchmarks and tests reach the fitting
#: engine through :mod:`microfit.fitting.internals` ([house] issue 23).
PRIVATE_IMPORTS_PENDING: dict[str, str] = {}


@pytest.mark.parametrize("area", [
    pytest.param(a, marks=pytest.mark.xfail(strict=True, reason=PRIVATE_IMPORTS_PENDING[a]))
    if a in PRIVATE_IMPORTS_PENDING else a for a in AREAS])
def test_no_import_of_another_packages_private_module(area):
    found = [r for p in _python_files() if _area(p) == area for r in private_module_imports(p)]
    assert not found, "imports of another package's private module:\n" + "\n".join(found)


def test_the_private_import_detector_finds_function_level_imports(monkeypatch):
    sample = ROOT / "microfit" / "maps" / "_house_sample.py"
    code = ("from ..fitting import _assess\nfrom ._solver import fit_lanes\n"
            "def f():\n    from microfit.cli._common import Parser\n"
            "    import microfit.fitting._problem as problem\n")
    monkeypatch.setattr(Path, "read_text", lambda self, encoding=None: code)
    assert private_module_imports(sample) == [
        "microfit/maps/_house_sample.py: microfit.cli._common",
        "microfit/maps/_house_sample.py: microfit.fitting._assess",
        "microfit/maps/_house_sample.py: microfit.fitting._problem"]


#: The private modules of three packages, all imported by the sample file below.
_SAMPLE_PRIVATE = ("microfit.cache._jax_compat", "microfit.cli._clock",
                   "microfit.fitting._derived")


@pytest.mark.parametrize("test_file, refused", [
    ("test_cli.py", ["microfit.cache._jax_compat", "microfit.fitting._derived"]),
    ("test_cache_trust.py", ["microfit.cli._clock", "microfit.fitting._derived"]),
    ("test_client.py", list(_SAMPLE_PRIVATE)),
    ("test_fit_house.py", list(_SAMPLE_PRIVATE))])
def test_a_packages_own_tests_may_import_its_private_modules(monkeypatch, test_file, refused):
    """``test_cli.py`` is the cli package's own test; ``test_client.py`` is not (the whole
    name, not a prefix of it), nor is ``test_fit_house.py`` the fitting package's."""
    sample = ROOT / "tests" / test_file
    code = ("import microfit.cli._clock\nfrom microfit.cache import _jax_compat\n"
            "from microfit.fitting._derived import derived_names\n")
    monkeypatch.setattr(Path, "read_text", lambda self, encoding=None: code)
    assert private_module_imports(sample) == [f"tests/{test_file}: {m}" for m in refused]


def package_graph(package="microfit"):
    """Subpackage -> subpackages it imports, counting every import (inside functions too)."""
    def home(name):
        parts = name.split(".")
        if len(parts) > 1 and (ROOT / parts[0] / parts[1]).is_dir():
            return ".".join(parts[:2])
        return None

    graph = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        source = home(_module_name(path))
        if source is None:
            continue
        targets = {home(t) for t in all_imports(path) if t.startswith(package + ".")}
        graph.setdefault(source, set()).update(t for t in targets if t and t != source)
    return graph


def test_no_import_circle_among_microfits_packages():
    cycles = _cycles(package_graph())
    assert not cycles, "package circles (every import):\n" + "\n".join(
        " <-> ".join(c) for c in cycles)


# ----------------------------------------------------------------------------- file length
#: A module longer than this states why in its docstring (a line starting ``Length:``).
MAX_LINES = 500

LONG_FILES = sorted(p for p in (ROOT / "microfit").rglob("*.py")
                    if len(p.read_text(encoding="utf-8").splitlines()) > MAX_LINES)

#: Long files another issue is reshaping, with the owner.
LONG_FILES_PENDING: dict[str, str] = {}


def _stated_length_reason(path: Path) -> bool:
    doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
    return any(line.strip().startswith("Length:") for line in doc.splitlines())


@pytest.mark.parametrize("rel", [
    pytest.param(r, marks=pytest.mark.xfail(strict=True, reason=LONG_FILES_PENDING[r]))
    if r in LONG_FILES_PENDING else r
    for r in [p.relative_to(ROOT).as_posix() for p in LONG_FILES] or ["(none)"]])
def test_no_long_file_without_a_stated_reason(rel):
    if rel == "(none)":
        return
    n = len((ROOT / rel).read_text(encoding="utf-8").splitlines())
    assert _stated_length_reason(ROOT / rel), (
        f"{rel}: {n} lines > {MAX_LINES}: split it by concern, or state the reason in its "
        f"docstring (a line starting 'Length:')")


def test_the_core_never_imports_the_harnesses():
    graph = import_graph()
    core = {m: t for m, t in graph.items() if not _inside(m, "microfit.tools")
            and not _inside(m, "microfit.cli")}
    reach = sorted(f"{m} -> {t}" for m, ts in core.items() for t in ts
                   if _inside(t, "microfit.tools"))
    assert not reach, reach
    # The suite's one import probe: after import microfit, .model, .data, .fitting.
    assert loaded_packages("core", ("microfit.tools",)) == []


# ----------------------------------------------------------------------------- package faces
def test_import_microfit_export_yields_the_package():
    """``from .export import export`` made ``microfit.export`` the function and hid the
    package ([house] issue 23): the package is what every spelling reaches, and calling it is
    :func:`microfit.export.export` (same signature)."""
    import inspect
    import sys
    import types

    import microfit
    import microfit.export as by_import
    from microfit import export as by_from

    package = sys.modules["microfit.export"]
    assert by_import is by_from is microfit.export is package
    assert isinstance(package, types.ModuleType) and callable(package)
    assert inspect.signature(package) == inspect.signature(package.export)


# ----------------------------------------------------------------------------- file modes
@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def _mode(path):
    return Path(path).stat().st_mode & 0o777


def test_every_kind_of_written_file_is_0644_under_umask_022(tmp_path, umask_022):
    """CSV, MERL, EXR, data_synth's CSV + sidecar, bench outputs, stress report, and the
    kinds other modules write through the same writer (fit JSON, chain .npz, PNG)."""
    from microfit import MeasurementTable
    from microfit.io import atomic, exr, merl
    from microfit.tools.bench import write_outputs

    import data_synth

    written = []
    rng = np.random.default_rng(0)
    w = np.tile([0.0, 0.0, 1.0], (4, 1))
    table = MeasurementTable.from_arrays(w, w, rng.uniform(0.1, 1.0, (4, 3)))
    table.to_csv(tmp_path / "table.csv")
    written.append("table.csv")
    merl.write_merl(tmp_path / "m.binary", np.full((3,) + merl.MERL_SHAPE, 0.5))
    written.append("m.binary")
    exr.export_lut(tmp_path / "albedo.exr")
    written.append("albedo.exr")
    data_synth.generate("gold", output=tmp_path / "synth.csv", samples=50, seed=1)
    written += ["synth.csv", "synth.truth.json"]
    row = dict(label="default", solver="lm", dtype="float64", n=10, loss="log", model="iso",
               starts=1, coarse=None, method="lsq", wall_s=0.01, rel_err=0.01, error="")
    out = dict(rows=[row], notes=[], quick=True, seeds=1, repeats=1, jax="-", python="-",
               machine="-", wall_s=1.0)
    paths = write_outputs(out, tmp_path)
    written += [p.name for p in paths.values()]
    # Written by other modules through the same writer: fit JSON, chain, PNG, stress report.
    atomic.atomic_write(tmp_path / "fit.json", json.dumps({"schema": "microfit.fit/1"}))
    buf = io.BytesIO()
    np.savez(buf, chain=np.zeros((2, 3)))
    atomic.atomic_write(tmp_path / "chain.npz", buf.getvalue())
    atomic.atomic_write(tmp_path / "stress.md", "# microfit stress report\n")
    with atomic.atomic_output(tmp_path / "fit.png", "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n")
    written += ["fit.json", "chain.npz", "stress.md", "fit.png"]
    modes = {name: oct(_mode(tmp_path / name)) for name in written}
    assert set(modes.values()) == {"0o644"}, modes
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(written)  # no temp files


def test_force_keeps_an_existing_files_mode_and_a_symlink(tmp_path, umask_022):
    from microfit.io.atomic import atomic_write

    target = tmp_path / "fit.json"
    atomic_write(target, "{}")
    target.chmod(0o600)
    atomic_write(target, '{"a": 1}', force=True)
    assert _mode(target) == 0o600 and target.read_text() == '{"a": 1}'
    link = tmp_path / "link.json"
    link.symlink_to(target.name)
    with pytest.raises(FileExistsError, match="already exists"):
        atomic_write(link, "{}")
    atomic_write(link, '{"b": 2}', force=True)
    assert link.is_symlink() and target.read_text() == '{"b": 2}' and _mode(target) == 0o600


@pytest.mark.parametrize("kind", ["fifo", "device", "folder"])
def test_special_targets_are_refused_even_with_force(tmp_path, kind):
    from microfit.io.atomic import atomic_write

    if kind == "fifo":
        path = tmp_path / "pipe"
        os.mkfifo(path)
    elif kind == "device":
        path = Path("/dev/null")
    else:
        path = tmp_path
    before = sorted(tmp_path.iterdir())
    with pytest.raises(OSError, match="not a regular file|is a directory") as err:
        atomic_write(path, "x", force=True)
    assert "\n" not in str(err.value) and not str(err.value).startswith("[Errno")
    assert sorted(tmp_path.iterdir()) == before


def test_a_file_created_during_the_write_is_not_clobbered(tmp_path):
    """Without force the final step is a hard link, which fails on a file that appeared after
    the first check: that file stays, the new content is not written, no temp file remains."""
    from microfit.io.atomic import atomic_output

    path = tmp_path / "out.csv"
    with pytest.raises(FileExistsError, match="already exists"):
        with atomic_output(path) as f:
            f.write("new")
            path.write_text("someone else's")
    assert path.read_text() == "someone else's"
    assert [p.name for p in tmp_path.iterdir()] == ["out.csv"]
