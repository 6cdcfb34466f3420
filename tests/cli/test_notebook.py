"""examples/uncertainty.ipynb runs from top to bottom (so it never rots) and shows what the
[posterior] issue asks for: the corner plot, a slice with its band, the parameter table.

``nbformat`` and ``nbclient`` are dev extras (``pip install -e ".[dev]"``): a missing one is a
collection error, not a skipped file. No clock is read (the kernel's own ``timeout`` only
stops a hung cell)."""

from __future__ import annotations

from pathlib import Path

import nbclient
import nbformat

NOTEBOOK = Path(__file__).resolve().parents[2] / "examples" / "uncertainty.ipynb"


def test_uncertainty_notebook_executes():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=240, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOK.parent)}})
    client.execute()
    outputs = [out for cell in nb.cells if cell.cell_type == "code" for out in cell.outputs]
    errors = [out for out in outputs if out.output_type == "error"]
    assert not errors, errors
    images = [out for out in outputs if "image/png" in out.get("data", {})]
    assert len(images) >= 3  # corner plot and two slices
    tables = [out for out in outputs if "text/markdown" in out.get("data", {})]
    assert tables and "posterior median" in tables[-1]["data"]["text/markdown"]
    text = "".join(out.get("text", "") for out in outputs if out.output_type == "stream")
    assert "converged: True" in text
