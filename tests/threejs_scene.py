"""three.js in headless Chromium, the machinery the three.js render checks share (not a test
module): the page that loads an exported ``.gltf`` with three.js's own ``GLTFLoader`` and draws
it in the shared scene (:mod:`render_scene`), read back as linear float radiance; the local
HTTP server it is served from (ES modules do not load from ``file://``); the ``browser``
fixture (skips loudly without Chromium or three.js), one Chromium for the whole test process
driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``: NUL-terminated JSON
messages on fds 3 and 4; no websocket package needed), each page in a tab of its own; and the
measured three.js bounds of the bundled fits (:data:`BOUND`).

Source: the Chrome DevTools Protocol (https://chromedevtools.github.io/devtools-protocol/):
``Target.createTarget`` / ``attachToTarget`` (flat sessions), ``Page.navigate``,
``Page.loadEventFired``, ``Runtime.evaluate`` (``awaitPromise``)."""

from __future__ import annotations

import atexit
import base64
import fcntl
import functools
import http.server
import json
import os
import re
import shutil
import subprocess
import threading

import numpy as np
import pytest
import render_scene as rs

THREE = rs.ROOT / ".tools" / "node_modules" / "three"

PAGE = r"""<!doctype html><html><head><meta charset="utf-8">
<script type="importmap">{"imports": {"three": "./three/build/three.module.js",
  "three/addons/": "./three/examples/jsm/"}}</script></head><body><pre id="out">pending</pre>
<script type="module">
const out = document.getElementById("out");
const errors = [];
window.addEventListener("error", (e) => errors.push(String(e.message)));
const origError = console.error;
console.error = (...a) => { errors.push(a.map(String).join(" ")); origError(...a); };
try {
  const THREE = await import("three");
  const { GLTFLoader } = await import("three/addons/loaders/GLTFLoader.js");
  const size = SIZE;
  const renderer = new THREE.WebGLRenderer({ antialias: false });
  renderer.setSize(size, size);
  const scene = new THREE.Scene();
  const camera = new THREE.OrthographicCamera(-1, 1, 1, -1, 0.1, 10);
  camera.position.set(0, 0, 5);
  camera.lookAt(0, 0, 0);
  const sun = new THREE.DirectionalLight(0xffffff, IRRADIANCE);
  sun.position.set(LX, LY, LZ);
  scene.add(sun);
  const gltf = await new GLTFLoader().loadAsync("./model.gltf");
  scene.add(gltf.scene);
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
  out.textContent = "PIXELS " + btoa(text) + " ERRORS " + JSON.stringify(errors);
} catch (e) {
  out.textContent = "FAILED " + String(e && e.stack || e) + " ERRORS " + JSON.stringify(errors);
}
</script></body></html>
"""

#: three.js against microfit's render of the target model (glTF's: the fit's own GGX,
#: height-correlated Smith and Schlick for the metals, plus ``fresnel_mix`` for the plastic),
#: log-RMS. Measured (three.js 0.187.0, Chromium 156 SwiftShader): gold 0.0525, brushed
#: 0.0701, plastic 0.0084; image means within 1.2 % (gold), 0.6 % (brushed). The metals'
#: difference is a ring at the highlight's edge (benchmarks/results/render/threejs_*.png):
#: three.js's specular anti-aliasing adds the screen-space variation of the normal to the
#: roughness (``geometryRoughness``, about 2 / 512 per pixel at the centre of this view);
#: microfit's gold rendered with ``r + 0.0039`` is 0.011 from three.js's picture.
BOUND = {"gold": 0.07, "brushed": 0.09, "plastic": 0.02}


def chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


@pytest.fixture(scope="module")
def browser():
    """The test process's one :class:`Chromium` (started by the first module that asks)."""
    path = chromium()
    if path is None:
        pytest.skip("SKIPPED LOUDLY: no headless Chromium; run `apt-get update && apt-get "
                    "install -y chromium` (the README's test setup)")
    if not (THREE / "build" / "three.module.js").is_file():
        pytest.skip("SKIPPED LOUDLY: three.js is not installed; run "
                    "`npm install --prefix .tools three` (the README's test setup)")
    if _BROWSER.get("chromium") is None or not _BROWSER["chromium"].alive():
        _BROWSER["chromium"] = Chromium(path)
    return _BROWSER["chromium"]


#: The process's Chromium (closed at exit; it also exits when its pipe closes).
_BROWSER = {}
atexit.register(lambda: _BROWSER.get("chromium") and _BROWSER["chromium"].close())

#: Chromium's flags: headless, software WebGL (SwiftShader), nothing else started.
FLAGS = ["--headless=new", "--no-sandbox", "--disable-gpu-sandbox", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--disable-extensions", "--no-first-run"]

#: A page is done when its status line ends in its console errors (both pages here write
#: ``... ERRORS [...]`` last, whether they drew or failed).
DONE = r"/ ERRORS \[/.test(document.body ? document.body.textContent : '')"


class Chromium:
    """One headless Chromium driven over the DevTools protocol on a pipe (fds 3 and 4)."""

    def __init__(self, path):
        to_chrome, from_chrome = os.pipe(), os.pipe()
        # Its ends moved above 9, so that the shell's redirections cannot clobber each other.
        theirs = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10)
                  for fd in (to_chrome[0], from_chrome[1])]
        os.close(to_chrome[0])
        os.close(from_chrome[1])
        shell = f'exec "$0" "$@" 3<&{theirs[0]} 4>&{theirs[1]} {theirs[0]}<&- {theirs[1]}>&-'
        self.proc = subprocess.Popen(["bash", "-c", shell, path, *FLAGS,
                                      "--remote-debugging-pipe", "about:blank"],
                                     pass_fds=theirs, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for fd in theirs:
            os.close(fd)
        self._out = os.fdopen(to_chrome[1], "wb", buffering=0)
        self._in = os.fdopen(from_chrome[0], "rb", buffering=0)
        self._buffer, self._id, self._events = b"", 0, []

    def alive(self):
        return self.proc.poll() is None

    def _message(self):
        while b"\0" not in self._buffer:
            chunk = self._in.read(1 << 20)
            assert chunk, f"Chromium closed its pipe (exit status {self.proc.poll()})"
            self._buffer += chunk
        message, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(message)

    def call(self, method, session=None, **params):
        """The result of the protocol ``method`` (events that arrive meanwhile are kept)."""
        self._id += 1
        message = {"id": self._id, "method": method, "params": params}
        if session is not None:
            message["sessionId"] = session
        self._out.write(json.dumps(message).encode() + b"\0")
        while True:
            answer = self._message()
            if answer.get("id") == self._id:
                assert "error" not in answer, (method, answer["error"])
                return answer["result"]
            self._events.append(answer)

    def _event(self, method, session):
        while True:
            for i, event in enumerate(self._events):
                if event.get("method") == method and event.get("sessionId") == session:
                    return self._events.pop(i)
            self._events.append(self._message())

    def dom(self, url, budget_ms):
        """The DOM of ``url`` in a new tab once :data:`DONE` holds (or ``budget_ms`` ran)."""
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        session = self.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        try:
            self.call("Page.enable", session)
            self.call("Page.navigate", session, url=url)
            self._event("Page.loadEventFired", session)
            wait = ("new Promise((done) => { const end = () => "
                    "done(document.documentElement.outerHTML); "
                    f"if ({DONE}) return end(); "
                    f"new MutationObserver(() => {{ if ({DONE}) end(); }})"
                    ".observe(document, {subtree: true, childList: true, characterData: true}); "
                    f"setTimeout(end, {budget_ms}); }})")
            value = self.call("Runtime.evaluate", session, expression=wait, awaitPromise=True,
                              returnByValue=True)
            return value["result"]["value"]
        finally:
            self.call("Target.closeTarget", targetId=target)
            self._events = [e for e in self._events if e.get("sessionId") != session]

    def close(self):
        if self.alive():
            self.call("Browser.close")
        self._out.close()
        self.proc.wait(timeout=60)
        self._in.close()


def serve(folder):
    """A local HTTP server of ``folder`` on 127.0.0.1 (a free port); ``(server, url)``."""
    handler = functools.partial(_Quiet, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_address[1]}"


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


def dump_dom(browser, url, budget_ms=60000):
    """The DOM of ``url`` after its scripts ran, from headless Chromium (software WebGL)."""
    return browser.dom(url, budget_ms)


def threejs_render(browser, gltf_path, folder, size=rs.SIZE, sup=rs.SUPER):
    """three.js's linear radiance ``(size, size, 3)`` of the glTF in the shared scene."""
    folder.mkdir(exist_ok=True)
    (folder / "three").symlink_to(THREE) if not (folder / "three").exists() else None
    shutil.copy(gltf_path, folder / "model.gltf")
    lx, ly, lz = (float(v) for v in rs.LIGHT)
    page = (PAGE.replace("SIZE", str(size * sup)).replace("IRRADIANCE", repr(rs.IRRADIANCE))
            .replace("LX", repr(lx)).replace("LY", repr(ly)).replace("LZ", repr(lz)))
    (folder / "page.html").write_text(page)
    server, url = serve(folder)
    try:
        dom = dump_dom(browser, url + "/page.html")
    finally:
        server.shutdown()
    m = re.search(r"PIXELS (\S+) ERRORS (\[.*?\])</pre>", dom, re.S)
    assert m, dom[-3000:]
    assert m.group(2) == "[]", m.group(2)
    n = size * sup
    px = np.frombuffer(base64.b64decode(m.group(1)), np.float32).reshape(n, n, 4)[::-1, :, :3]
    return px.astype(np.float64).reshape(size, sup, size, sup, 3).mean(axis=(1, 3))
