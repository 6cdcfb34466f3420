"""``read_fit_document`` / ``load_fit`` against hostile documents (``tests/data/fit_json/``).

Each corpus document must be refused with one :class:`FitDocumentError` (a ``ValueError``)
whose one-line, printable message starts with the file's path and holds the expected
fragment (the JSON path and the reason); no other exception (``KeyError``,
``RecursionError``, ``TypeError``) may escape. The valid documents load, and what loads
evaluates.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

import microfit
from microfit.io import fit_json

DATA = Path(__file__).resolve().parents[1] / "data" / "fit_json"
CASES = json.loads((DATA / "expected.json").read_text())["cases"]
VALID = sorted(p.name for p in DATA.glob("valid_*.json"))


def test_corpus_is_large():
    assert len(CASES) >= 25
    assert set(CASES) | set(VALID) | {"expected.json"} == {p.name for p in DATA.iterdir()}


@pytest.mark.parametrize("name", sorted(CASES))
def test_hostile_document_refused(name):
    path = DATA / name
    with pytest.raises(fit_json.FitDocumentError) as info:
        fit_json.read_fit_document(path)
    message = str(info.value)
    assert message.isprintable() and "\n" not in message, repr(message)
    assert message.startswith(f"{path}: "), message
    assert CASES[name] in message, message
    with pytest.raises(ValueError, match="^" + str(path).replace(".", r"\.")):
        microfit.load_fit(path)


def test_deep_nesting_of_a_parsed_document():
    """The structure check walks the document without recursion (5,000 levels: deeper
    than Python's recursion limit)."""
    assert sys.getrecursionlimit() < 5000
    doc = json.loads((DATA / "valid_iso.json").read_text())
    deep = inner = []
    for _ in range(5000):
        inner.append([])
        inner = inner[0]
    doc["fit"]["extra"] = deep
    with pytest.raises(fit_json.FitDocumentError, match="fit.extra.*nested deeper than 32"):
        fit_json.validate_fit_document(doc, "doc")


def test_document_size_limit(tmp_path):
    """A file larger than the limit is refused before it is read (a sparse file here)."""
    path = tmp_path / "huge.json"
    with open(path, "wb") as f:
        f.truncate(fit_json.MAX_DOCUMENT_BYTES + 1)
    with pytest.raises(fit_json.FitDocumentError, match="huge.json: .* bytes"):
        fit_json.read_fit_document(path)


def test_special_files_refused(tmp_path):
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    with pytest.raises(OSError, match="FIFO"):
        fit_json.read_fit_document(fifo)
    with pytest.raises(OSError, match="character device"):
        fit_json.read_fit_document("/dev/zero")


@pytest.mark.parametrize("name", VALID)
def test_valid_documents_load_and_evaluate(name):
    doc = fit_json.read_fit_document(DATA / name)
    result = microfit.load_fit(DATA / name)
    assert result.model == microfit.Model(**doc["model"])
    assert result.converged is doc["fit"]["converged"] is True
    wi = np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 0.95]])
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    value = np.asarray(result.eval(wi, wi[::-1]))
    assert value.shape == (2, 3) and np.all(np.isfinite(value)) and np.all(value > 0)


def test_written_documents_state_their_conventions(tmp_path):
    """What the writer writes is read back, conventions included."""
    doc = fit_json.read_fit_document(DATA / "valid_iso.json")
    path = tmp_path / "copy.json"
    fit_json.write_fit_document(doc, path)
    assert fit_json.read_fit_document(path) == doc
    assert doc["conventions"] == fit_json.CONVENTIONS
    assert doc["conventions"]["rotation_unit"] == "radians"
    assert doc["conventions"]["colour_space"] == "linear Rec.709"
