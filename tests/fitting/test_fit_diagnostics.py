"""The fit's diagnostics record (:class:`microfit.fitting.diagnostics.FitDiagnostics`).

The ``fit`` block of a real document round-trips through it key for key, in order; its fields
are the keys the fits write (no key outside them can be set); attribute and mapping access
agree.
"""

from __future__ import annotations

import contextlib
import io
import json

import pytest

import microfit
from microfit import cli
from microfit.fitting.diagnostics import FIELDS, FitDiagnostics
from fit_cases import gold_like_table

#: Fields no run of this file writes, and which producer writes them.
WRITTEN_ELSEWHERE = {"robust_downweighted": "fit(loss='robust')",
                     "batch": "fit_batch", "engine": "fit_batch"}


@pytest.fixture(scope="module")
def table():
    return gold_like_table(300, 1)


@pytest.fixture(scope="module")
def document(table, tmp_path_factory):
    """``microfit fit --posterior`` of the table: the document, its path and the fit block."""
    folder = tmp_path_factory.mktemp("diag")
    csv = folder / "t.csv"
    table.to_csv(csv)
    out = folder / "fit.json"
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        status = cli.main([str(a) for a in ("fit", csv, "-o", out, "--posterior", "--walkers",
                                            "10", "--steps", "4", "--quiet")])
    assert out.exists(), (status, err.getvalue())
    return out, json.loads(out.read_text())["fit"]


def test_fit_block_round_trips(document):
    """Every key of a real document's ``fit`` block, in order, through from_dict/to_dict and
    through ``load_fit``; nothing left over as an unknown key."""
    path, block = document
    record = FitDiagnostics.from_dict(block)
    assert list(record.to_dict().items()) == list(block.items())
    assert set(block) <= set(FIELDS)
    read = microfit.load_fit(path).diagnostics
    assert isinstance(read, FitDiagnostics)
    assert list(read.to_dict().items()) == list(block.items())


def test_fields_are_the_keys_a_fit_writes(document, table):
    """The fields are exactly the keys written: the CLI's (with a posterior), a coarse-to-fine
    fit's ``refine_s``, and the few listed with their producer. A key outside them is refused
    as an attribute and as an item."""
    _, block = document
    coarse = microfit.fit(table, microfit.Model(), coarse=100)
    assert "refine_s" in coarse.diagnostics and "refine_s" not in block
    assert set(FIELDS) == set(block) | set(coarse.diagnostics) | set(WRITTEN_ELSEWHERE)
    with pytest.raises(AttributeError, match="no field 'colour'"):
        coarse.diagnostics.colour = 1
    with pytest.raises(KeyError, match="not a FitDiagnostics field"):
        coarse.diagnostics["colour"] = 1
    with pytest.raises(TypeError):
        FitDiagnostics(colour=1)


def test_attribute_and_mapping_access_agree(document):
    """``d.key`` and ``d["key"]`` (also ``get``, ``in``, iteration) give the same values; an
    absent field reads ``None`` and is missing from the mapping; a document's unknown key is
    kept (read-only) and written back."""
    _, block = document
    d = FitDiagnostics.from_dict(dict(block, from_the_future=3))
    for name in FIELDS:
        if name in block:
            assert getattr(d, name) == d[name] == d.get(name) == block[name]
        else:
            assert getattr(d, name) is None and name not in d and d.get(name, 7) == 7
    assert list(d) == list(block) + ["from_the_future"]
    assert d.to_dict()["from_the_future"] == 3 and len(d) == len(block) + 1
    d["converged"] = False  # the dict form's writes of a field: the attribute changes
    assert d.converged is False and d.pop("refine_s", None) is None
    del d["posterior"]
    assert d.posterior is None and "posterior" not in d.to_dict()
