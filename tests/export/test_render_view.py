"""``microfit view``: the page is one self-contained file (three.js inlined, no URL to fetch),
loads in headless Chromium from ``file://`` with no console error, and in its ``#check`` mode
its canvas draws what microfit renders of the fit in the shared scene (:mod:`render_scene`),
within the three.js bound of :mod:`threejs_scene`."""

from __future__ import annotations

import base64
import re

import numpy as np
import pytest
import render_scene as rs
from helpers import cli_in_process
from threejs_scene import BOUND, browser, dump_dom  # noqa: F401 (fixture)


@pytest.fixture(scope="module")
def gold_page(tmp_path_factory):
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


def test_maps_page_shows_the_roughness_error_as_a_toggle(tmp_path, browser, capsys):  # noqa: F811
    """A maps folder's page has the standard-error toggle; its ``#check-stderr`` drawing puts
    on the quad the ramp colour of each texel's relative error of alpha (0.01 / alpha here:
    10 % on the left half, 2 % on the right)."""
    from maps_cases import make_maps

    from microfit import Model
    from microfit.cli.view import ramp_colour

    h = w = 8
    alpha = np.where(np.arange(w)[None, :] < w // 2, 0.1, 0.5) * np.ones((h, 1))
    folder = make_maps(tmp_path / "maps", Model(), {"alpha": alpha,
                                                   "f0": np.full((h, w, 3), 0.9)}, h, w)
    out = tmp_path / "maps.html"
    proc = cli_in_process(["view", folder, "-o", out, "--quiet"], capsys)
    assert proc.returncode == 0, proc.stderr
    assert 'id="stderr" type="checkbox"' in out.read_text()
    assert "READY ERRORS []" in dump_dom(browser, out.as_uri())
    dom = dump_dom(browser, out.as_uri() + "#check-stderr")
    m = re.search(r"PIXELS (\d+) (\S+) ERRORS (\[.*?\])</pre>", dom, re.S)
    assert m and m.group(3) == "[]", re.findall(r'<pre id="check">.{0,500}', dom)
    n = int(m.group(1))
    px = np.frombuffer(base64.b64decode(m.group(2)), np.float32).reshape(n, n, 4)[::-1, :, :3]
    lit = px.sum(axis=-1) > 1e-4
    cols = np.nonzero(lit.any(axis=0))[0]
    centre = 0.5 * (cols.min() + cols.max())
    xs = np.arange(n)[None, :] * np.ones((n, 1))
    margin = 0.1 * (cols.max() - cols.min())  # away from the quad's edges and the halves' seam
    left = lit & (xs < centre - margin) & (xs > cols.min() + margin)
    right = lit & (xs > centre + margin) & (xs < cols.max() - margin)

    def linear(srgb):
        c = np.asarray(srgb, np.float64) / 255.0
        return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)

    for half, rel in ((left, 0.1), (right, 0.02)):
        assert half.sum() > 100
        np.testing.assert_allclose(px[half].mean(axis=0), linear(ramp_colour(rel)), atol=0.01)
    assert not np.allclose(ramp_colour(0.1), ramp_colour(0.02))
    rs.figure("view_maps_stderr.png", [px])


def test_a_bad_three_folder_is_one_line_and_nothing_written(gold_page, capsys, monkeypatch):
    root, src, _ = gold_page
    monkeypatch.setenv("MICROFIT_THREE", str(root / "nowhere"))
    out = root / "bad.html"
    proc = cli_in_process(["view", src, "-o", out], capsys)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert "MICROFIT_THREE" in proc.stderr and not out.exists()
