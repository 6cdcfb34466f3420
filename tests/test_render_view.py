"""``microfit view``: the page is one self-contained file (three.js inlined, no URL to fetch),
loads in headless Chromium from ``file://`` with no console error, and in its ``#check`` mode
its canvas draws what microfit renders of the fit in the shared scene (:mod:`render_scene`),
within the three.js bound of :mod:`test_render_threejs`."""

from __future__ import annotations

import base64
import re

import numpy as np
import pytest
import render_scene as rs
from helpers import cli_in_process
from test_render_threejs import BOUND, browser, dump_dom  # noqa: F401 (fixture)


@pytest.fixture(scope="module")
def gold_page(tmp_path_factory):
    from microfit.cli.view import three_root

    if three_root() is None:
        pytest.skip("SKIPPED LOUDLY: three.js is not installed; run "
                    "`npm install --prefix .tools three` (the README's test setup)")
    root = tmp_path_factory.mktemp("view")
    fit = rs.bundled_fit("gold")
    src = root / "gold.json"
    fit.to_json(src)
    return root, src, fit


def test_page_is_self_contained_and_loads_without_error(gold_page, browser, capsys):  # noqa: F811
    root, src, _ = gold_page
    out = root / "view.html"
    proc = cli_in_process(["view", src, "-o", out, "--quiet"], capsys)
    assert proc.returncode == 0, proc.stderr
    html = out.read_text()
    # Nothing to fetch: no http(s) URL in any src/href/import, every module a data: URL.
    assert not re.search(r"""(src|href)\s*=\s*["']https?:""", html)
    assert not re.search(r"""import\s*\(?\s*["']https?:""", html)
    dom = dump_dom(browser, out.as_uri())
    assert 'READY ERRORS []' in dom, re.findall(r'<pre id="check">.{0,500}', dom)
    # The check mode of the same page: the radiance of the render-check scene.
    dom = dump_dom(browser, out.as_uri() + "#check")
    m = re.search(r"PIXELS (\d+) (\S+) ERRORS (\[.*?\])</pre>", dom, re.S)
    assert m and m.group(3) == "[]", re.findall(r'<pre id="check">.{0,500}', dom)
    n = int(m.group(1))
    px = np.frombuffer(base64.b64decode(m.group(2)), np.float32).reshape(n, n, 4)[::-1, :, :3]
    sup = n // rs.SIZE
    theirs = px.astype(np.float64).reshape(rs.SIZE, sup, rs.SIZE, sup, 3).mean(axis=(1, 3))
    ours = rs.microfit_render(gold_page[2].model, gold_page[2].model_params())
    assert rs.log_rms(theirs, ours) < BOUND["gold"]
    rs.figure("view_gold.png", [ours, theirs, 10 * np.abs(theirs - ours)])


def test_existing_page_is_kept_without_force(gold_page, capsys):
    root, src, _ = gold_page
    out = root / "kept.html"
    out.write_text("mine")
    proc = cli_in_process(["view", src, "-o", out], capsys)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert out.read_text() == "mine"
