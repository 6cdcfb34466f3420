"""``microfit view FIT.json|MAPS_DIR -o view.html``: one self-contained page to look at the
material -- its glTF export drawn by three.js (bundled with microfit, :data:`THREE_VERSION`,
inlined into the page; it loads nothing from the network) on a sphere (a maps folder: on its quad) under a key and
a fill light and a room environment the user turns, beside the fit report and the standard
errors of the exported values (the export's sidecar). For a maps folder a toggle shows the
relative standard error of the roughness on the quad instead of the material
(:func:`stderr_overlay`: a colour ramp over 0.1 % - 100 %, unlit, from the roughness EXR's
``stderr`` channel).

The page's ``#check`` mode draws the render-check scene instead (orthographic camera from +z,
one directional light, no environment) into a float render target and writes the linear
radiance into the page (``<pre id="check">``, base64 float32), so a test can compare the
page's own picture with microfit's render of the same view; ``#check-stderr`` draws the
standard-error overlay the same way.
"""

from __future__ import annotations

import argparse
import base64
import json
import re
from pathlib import Path

from ._common import CLIError, printable
from ._paths import check_input, check_output, plan_files

EXAMPLES = """\
examples:
  microfit view gold_fit.json -o gold.html
  microfit view maps/ -o maps.html
"""

#: The three.js release the page inlines, bundled with microfit (``microfit/data``, MIT
#: licence inside; written by ``scripts/vendor_three``). ``$MICROFIT_THREE`` (a ``three``
#: package folder) replaces it.
THREE_VERSION = "0.187.0"
#: The three.js modules the page uses (paths in the ``three`` package).
ENTRIES = ("build/three.module.js", "examples/jsm/loaders/GLTFLoader.js",
           "examples/jsm/controls/OrbitControls.js",
           "examples/jsm/environments/RoomEnvironment.js")
_IMPORT = re.compile(r"""(\bfrom\s*|\bimport\s*\(?\s*)(['"])([^'"]+)\2""")


def bundled_three() -> Path:
    """The zip of three.js modules shipped with microfit."""
    return Path(__file__).resolve().parents[1] / "data" / f"three-{THREE_VERSION}.zip"


def three_reader():
    """``read(rel) -> str`` of the three.js sources: ``$MICROFIT_THREE`` if set, else the
    bundled zip. Raises :class:`CLIError` (one line) when neither can be read."""
    import os
    import zipfile

    folder = os.environ.get("MICROFIT_THREE")
    if folder:
        if not (Path(folder) / ENTRIES[0]).is_file():
            raise CLIError(f"MICROFIT_THREE={printable(folder)}: not a three package folder "
                           f"(no {ENTRIES[0]})")
        return lambda rel: (Path(folder) / rel).read_text(encoding="utf-8")
    try:
        archive = zipfile.ZipFile(bundled_three())
    except (OSError, zipfile.BadZipFile) as exc:
        raise CLIError(f"{bundled_three()}: the bundled three.js cannot be read ({exc}); "
                       "reinstall microfit or set MICROFIT_THREE") from None
    return lambda rel: archive.read(rel).decode("utf-8")


def _key(rel):
    return "three" if rel == "build/three.module.js" else "three/" + rel


def module_files(read) -> list:
    """The paths of every module the :data:`ENTRIES` import, transitively."""
    return list(_modules(read))


def _modules(read) -> dict:
    """``{path: text}`` of the :data:`ENTRIES` and what they import, relative imports
    rewritten to the bare specifiers of :func:`import_map`."""
    out, todo = {}, list(ENTRIES)
    while todo:
        rel = todo.pop()
        if rel in out:
            continue
        text = read(rel)

        def bare(match, rel=rel):
            spec = match.group(3)
            if spec.startswith("."):
                target = (Path(rel).parent / spec).as_posix()
                parts = []
                for part in target.split("/"):
                    if part == "..":
                        parts.pop()
                    elif part != ".":
                        parts.append(part)
                target = "/".join(parts)
                todo.append(target)
                spec = _key(target)
            elif spec != "three":
                return match.group(0)
            return f"{match.group(1)}{match.group(2)}{spec}{match.group(2)}"

        out[rel] = _IMPORT.sub(bare, text)
    return out


def import_map(read) -> dict:
    """Every module the :data:`ENTRIES` need, as ``specifier -> data: URL``, so the page needs
    no server and no network; ``read`` from :func:`three_reader`."""
    return {_key(rel): "data:text/javascript;base64,"
            + base64.b64encode(text.encode("utf-8")).decode("ascii")
            for rel, text in _modules(read).items()}


#: Relative standard errors at the two ends of the overlay's colour ramp (log scale).
STDERR_RANGE = (1e-3, 1.0)
#: The ramp's colours (sRGB bytes), low to high error: blue, cyan, green, yellow, red.
RAMP = ((49, 54, 149), (69, 173, 209), (102, 189, 99), (254, 224, 70), (215, 48, 39))
#: Texels without a fitted value or error (unfitted, masked): grey.
NO_VALUE = (128, 128, 128)


def ramp_colour(relative):
    """sRGB bytes ``(..., 3)`` of the overlay for relative standard errors ``relative``:
    piecewise linear in ``log10`` over :data:`STDERR_RANGE` through :data:`RAMP`, clamped at
    both ends; :data:`NO_VALUE` where it is not a finite positive number."""
    import numpy as np

    rel = np.asarray(relative, np.float64)
    ok = np.isfinite(rel) & (rel > 0)
    lo, hi = np.log10(STDERR_RANGE[0]), np.log10(STDERR_RANGE[1])
    t = np.clip((np.log10(np.where(ok, rel, 1.0)) - lo) / (hi - lo), 0.0, 1.0)
    ramp = np.asarray(RAMP, np.float64)
    x = t * (len(RAMP) - 1)
    i = np.minimum(x.astype(int), len(RAMP) - 2)
    w = (x - i)[..., None]
    rgb = np.rint(ramp[i] * (1 - w) + ramp[i + 1] * w)
    return np.where(ok[..., None], rgb, np.asarray(NO_VALUE, np.float64)).astype(np.uint8)


def stderr_overlay(maps):
    """The overlay of a maps folder (:class:`~microfit.export.gltf_maps.ParameterMaps`): the
    relative standard error of its roughness (``alpha``, or ``alpha_x`` when anisotropic) per
    texel as :func:`ramp_colour` RGBA rows (row 0 first), base64, for the page; ``None`` when
    the roughness EXR has no ``stderr`` channel."""
    import numpy as np

    from ..io.exr import ExrError, exr_info, read_exr_rows

    name = "alpha_x" if maps.model.anisotropic else "alpha"
    try:
        exr = maps.manifest_path.parent / str(maps.manifest["files"][name]["file"])
        if "stderr.Y" not in exr_info(exr)[2]:
            return None
        err = read_exr_rows(exr, ["stderr.Y"], 0, maps.height - 1)[..., 0].astype(np.float64)
    except (ExrError, KeyError, TypeError, OSError):
        return None
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = err.reshape(-1) / maps.params[name]
    rgba = np.concatenate([ramp_colour(rel), np.full((rel.size, 1), 255, np.uint8)], axis=1)
    return {"name": name, "width": maps.width, "height": maps.height,
            "range": list(STDERR_RANGE),
            "rgba": base64.b64encode(rgba.tobytes()).decode("ascii")}


def page(gltf_doc, report, stderr_rows, title, check, quad=False, overlay=None) -> str:
    """The HTML text: ``gltf_doc`` (a glTF JSON dict with embedded buffers), the report text,
    rows ``(name, value, stderr)``, the render-check scene ``check`` (light, irradiance), the
    maps' standard-error ``overlay`` (:func:`stderr_overlay`) or ``None``."""
    imports = json.dumps({"imports": import_map(three_reader())})
    rows = "\n".join(f"<tr><td>{_esc(n)}</td><td>{_esc(v)}</td><td>{_esc(s)}</td></tr>"
                     for n, v, s in stderr_rows)
    config = json.dumps({"gltf": gltf_doc, "light": list(check[0]), "irradiance": check[1],
                         "quad": quad, "stderr": overlay})
    head = "8-bit error (the stderr maps are in the EXR files)" if quad else "standard error"
    toggle = "" if overlay is None else (
        f'<label><input id="stderr" type="checkbox"> relative standard error of '
        f'{_esc(overlay["name"])} (blue {overlay["range"][0]:.1%} to red '
        f'{overlay["range"][1]:.0%}, log scale; grey: not fitted)</label>')
    return (_PAGE.replace("__TITLE__", _esc(title)).replace("__IMPORTS__", imports)
            .replace("__ERRHEAD__", _esc(head)).replace("__TOGGLE__", toggle)
            .replace("__REPORT__", _esc(report)).replace("__ROWS__", rows)
            .replace("__CONFIG__", config.replace("</", "<\\/")))


def _esc(text):
    return (str(text).replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
            .replace('"', "&quot;"))


def _fmt(v):
    import numpy as np

    a = np.atleast_1d(np.asarray(v, float))
    return ", ".join(f"{x:.4g}" for x in a)


def file_plan(args):
    """The checked :class:`~microfit.io.guard.FilePlan` of ``microfit view``: the fit JSON
    (or a maps folder's ``maps.json``) in, the page out (not an input, by any path);
    nothing is read or written."""
    out = Path(args.output)
    if out.suffix.lower() not in (".html", ".htm"):
        raise CLIError(f"-o {printable(args.output)}: the page's name ends in .html")
    source = Path(args.source)
    manifest = source / "maps.json" if source.is_dir() else source
    inputs = [check_input("", manifest, what="a fit JSON or a fit-maps folder's maps.json")]
    return plan_files(inputs, [check_output("-o", out, force=args.force)])


def run(args):
    """``microfit view``: returns the exit status."""
    files = file_plan(args)
    import tempfile

    import jax

    jax.config.update("jax_enable_x64", True)
    from ..export import UnsupportedExport, export
    from ..export import preview as pv
    from ..export.gltf_maps import MapsExportError, export_maps, is_maps
    from ..fitting.result import load_fit
    from ..io.atomic import atomic_write
    from ..io.guard import write_outputs

    out = Path(args.output)
    three_reader()  # a bad MICROFIT_THREE or a broken install: said before any work
    source = Path(args.source)
    check = (tuple(float(v) for v in pv.DEFAULT_LIGHT), 3.0)
    with tempfile.TemporaryDirectory() as tmp:
        gltf_path = Path(tmp) / "material.gltf"
        try:
            if is_maps(source):
                result = export_maps(source, gltf_path)
                report = result.summary().split("\n", 1)[-1]
                summary = result.maps.manifest.get("summary")
                if summary:
                    report += "\n\nmaps summary: " + json.dumps(summary, indent=1)
                rows = [(k, "map", f"median 8-bit error {q['median_abs']:.3g}")
                        for k, q in result.material.quantisation.items()]
                quad = True
                overlay = stderr_overlay(result.maps)
            elif source.is_file():
                fit = load_fit(source)
                result = export(fit, "gltf", gltf_path)
                report = fit.summary() + "\n\n" + result.summary().split("\n", 1)[-1]
                rows = [(k, _fmt(result.values[k]), _fmt(result.stderr[k]))
                        for k in result.values]
                quad, overlay = False, None
            else:
                raise CLIError(f"{source}: no such file or maps folder")
        except (UnsupportedExport, MapsExportError, ValueError, OSError) as err:
            raise CLIError(str(err))
        doc = json.loads(gltf_path.read_text(encoding="utf-8"))
    html = page(doc, report, rows, source.name, check, quad=quad, overlay=overlay)
    with write_outputs(files):
        atomic_write(out, html, force=args.force)
    if not args.quiet:
        print(f"view: wrote {printable(out)} ({len(html) // 1024} KiB, three.js inlined)")
    return 0


def add_parser(sub):
    """Register ``microfit view`` on the subparsers ``sub``."""
    p = sub.add_parser(
        "view", help="write one self-contained HTML page showing the material (three.js)",
        description="The material (its glTF export) drawn by three.js on a sphere, or a maps "
        "folder on its quad, under a few lights and an environment you can turn, beside the "
        "fit report and the standard errors. One file; nothing is loaded from the network.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", help="fit JSON (microfit.fit/1), or a microfit fit-maps folder")
    p.add_argument("-o", "--output", required=True, help="the page (view.html)")
    p.add_argument("-f", "--force", action="store_true", help="overwrite an existing page")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=run)


_PAGE = r"""<!doctype html>
<html><head><meta charset="utf-8"><title>microfit view: __TITLE__</title>
<script type="importmap">__IMPORTS__</script>
<style>
body { margin: 0; font: 13px/1.4 sans-serif; display: flex; background: #202124; color: #ddd; }
#view { flex: none; }
#side { padding: 12px; overflow: auto; max-height: 100vh; }
pre { white-space: pre-wrap; font-size: 12px; }
table { border-collapse: collapse; } td { padding: 2px 8px; border-bottom: 1px solid #444; }
label { display: block; margin: 6px 0; }
</style></head>
<body><div id="view"></div>
<div id="side"><h3>__TITLE__</h3>
<label>environment turn <input id="turn" type="range" min="0" max="360" value="0"></label>
<label>exposure <input id="exposure" type="range" min="-4" max="4" step="0.1" value="0"></label>
__TOGGLE__
<table><tr><td>glTF value</td><td>value</td><td>__ERRHEAD__</td></tr>__ROWS__</table>
<pre id="report">__REPORT__</pre><pre id="check"></pre></div>
<script id="config" type="application/json">__CONFIG__</script>
<script type="module">
const status = document.getElementById("check");
const errors = [];
window.addEventListener("error", (e) => errors.push(String(e.message)));
const consoleError = console.error;
console.error = (...a) => { errors.push(a.map(String).join(" ")); consoleError(...a); };
try {
  const THREE = await import("three");
  const { GLTFLoader } = await import("three/examples/jsm/loaders/GLTFLoader.js");
  const { OrbitControls } = await import("three/examples/jsm/controls/OrbitControls.js");
  const { RoomEnvironment } = await import("three/examples/jsm/environments/RoomEnvironment.js");
  const config = JSON.parse(document.getElementById("config").textContent);
  const gltf = await new GLTFLoader().parseAsync(JSON.stringify(config.gltf), "");
  const check = location.hash === "#check" || location.hash === "#check-stderr";
  // The standard-error overlay (maps): an unlit heat map in place of each mesh's material.
  const originals = new Map();
  gltf.scene.traverse((o) => { if (o.isMesh) originals.set(o, o.material); });
  let heat = null;
  if (config.stderr) {
    const s = config.stderr;
    const bytes = Uint8Array.from(atob(s.rgba), (c) => c.charCodeAt(0));
    const tex = new THREE.DataTexture(bytes, s.width, s.height, THREE.RGBAFormat);
    tex.colorSpace = THREE.SRGBColorSpace;  // ramp bytes are sRGB; rows as the glTF's textures
    tex.magFilter = THREE.NearestFilter;
    tex.needsUpdate = true;
    heat = new THREE.MeshBasicMaterial({ map: tex });
  }
  const showStderr = (on) => originals.forEach((m, o) => { o.material = on && heat ? heat : m; });
  showStderr(location.hash === "#check-stderr");
  const size = check ? 512 : 640;
  const renderer = new THREE.WebGLRenderer({ antialias: !check });
  renderer.setSize(size, size);
  document.getElementById("view").appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  scene.add(gltf.scene);
  if (check) {
    // The render-check scene: orthographic from +z, one directional light, nothing else.
    const camera = new THREE.OrthographicCamera(-1, 1, 1, -1, 0.1, 10);
    camera.position.set(0, 0, 5);
    camera.lookAt(0, 0, 0);
    const sun = new THREE.DirectionalLight(0xffffff, config.irradiance);
    sun.position.set(...config.light);
    scene.add(sun);
    const target = new THREE.WebGLRenderTarget(size, size, { type: THREE.FloatType });
    renderer.setRenderTarget(target);
    renderer.render(scene, camera);
    const pixels = new Float32Array(size * size * 4);
    renderer.readRenderTargetPixels(target, 0, 0, size, size, pixels);
    const bytes = new Uint8Array(pixels.buffer);
    let text = "";
    for (let i = 0; i < bytes.length; i += 8192) {
      text += String.fromCharCode.apply(null, bytes.subarray(i, i + 8192));
    }
    status.textContent = "PIXELS " + size + " " + btoa(text) + " ERRORS " + JSON.stringify(errors);
  } else {
    const camera = new THREE.PerspectiveCamera(30, 1, 0.1, 100);
    camera.position.set(0, 0, config.quad ? 2.6 : 4.2);
    const controls = new OrbitControls(camera, renderer.domElement);
    const key = new THREE.DirectionalLight(0xffffff, config.irradiance);
    key.position.set(...config.light);
    const fill = new THREE.DirectionalLight(0xffffff, 0.3 * config.irradiance);
    fill.position.set(0.8, -0.2, 0.6);
    scene.add(key, fill);
    const pmrem = new THREE.PMREMGenerator(renderer);
    scene.environment = pmrem.fromScene(new RoomEnvironment(), 0.04).texture;
    scene.background = new THREE.Color(0x303134);
    renderer.toneMapping = THREE.NeutralToneMapping;
    const turn = document.getElementById("turn");
    const exposure = document.getElementById("exposure");
    const draw = () => {
      scene.environmentRotation.y = THREE.MathUtils.degToRad(Number(turn.value));
      renderer.toneMappingExposure = Math.pow(2, Number(exposure.value));
      controls.update();
      renderer.render(scene, camera);
    };
    controls.addEventListener("change", draw);
    const box = document.getElementById("stderr");
    if (box) box.addEventListener("change", () => { showStderr(box.checked); draw(); });
    turn.addEventListener("input", draw);
    exposure.addEventListener("input", draw);
    draw();
    status.textContent = "READY ERRORS " + JSON.stringify(errors);
  }
} catch (e) {
  status.textContent = "FAILED " + String(e && e.stack || e) + " ERRORS " + JSON.stringify(errors);
}
</script></body></html>
"""
