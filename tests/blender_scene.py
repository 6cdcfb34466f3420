"""Blender (the ``bpy`` wheel in ``.tools/bpy``) for the render checks (not a test module): the
``bpy_python`` fixture (skips loudly where bpy is missing), one Blender process for the whole
test process that runs each script as a fresh ``bpy`` process would (:func:`run_in_bpy`: the
factory settings read first, its own ``sys.argv``, its stdout and stderr in files of its own;
each ``import bpy`` costs seconds), the Cycles driver :data:`SCENE` that runs an exported or
built script and renders the shared scene (:mod:`render_scene`) to EXR
(:func:`cycles_render`), and the head of a build script that imports a glTF
(:data:`IMPORT_HEAD`)."""

from __future__ import annotations

import atexit
import json
import os
import select
import subprocess
from pathlib import Path

import numpy as np
import pytest
import render_scene as rs

BPY_PYTHON = rs.ROOT / ".tools" / "bpy" / "bin" / "python"
SAMPLES = 64

SCENE = r'''
import math, runpy, sys
import bpy
import numpy as np

script, out, size, samples, light, irradiance = sys.argv[-6:]
size, samples, irradiance = int(size), int(samples), float(irradiance)
light = [float(v) for v in light.split(",")]
bpy.ops.wm.read_factory_settings(use_empty=True)
ns = runpy.run_path(script)
ns["build"]()
sphere = bpy.context.active_object
bpy.ops.object.shade_smooth()
# microfit's sphere has its poles along +y (up on screen) and its tangent dp/dphi, phi from
# +z towards +x; Blender's UV sphere has them along z with u increasing counter-clockwise.
sphere.rotation_euler = (-0.5 * math.pi, 0.0, 0.0)
scene = bpy.context.scene
cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
cam.data.type = "ORTHO"
cam.data.ortho_scale = 2.0
cam.location = (0.0, 0.0, 5.0)
scene.collection.objects.link(cam)
scene.camera = cam
sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
sun.data.energy = irradiance
sun.data.angle = 0.0
scene.collection.objects.link(sun)
# The sun shines along its local -z: point local +z at the light.
z = np.asarray(light) / np.linalg.norm(light)
import mathutils
sun.rotation_euler = mathutils.Vector(z.tolist()).to_track_quat("Z", "Y").to_euler()
world = bpy.data.worlds.new("w")
world.use_nodes = True
world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
scene.world = world
scene.render.engine = "CYCLES"
scene.cycles.device = "CPU"
scene.cycles.samples = samples
scene.cycles.use_denoising = False
scene.cycles.use_adaptive_sampling = False
scene.cycles.max_bounces = 0
scene.cycles.pixel_filter_type = "BOX"
scene.cycles.filter_width = 1.0
scene.cycles.seed = 0
scene.render.resolution_x = scene.render.resolution_y = size
scene.render.resolution_percentage = 100
scene.view_settings.view_transform = "Standard"
scene.render.image_settings.file_format = "OPEN_EXR"
scene.render.image_settings.color_depth = "32"
scene.render.filepath = out
bpy.ops.render.render(write_still=True)
'''


@pytest.fixture(scope="module")
def bpy_python():
    if not BPY_PYTHON.exists():
        pytest.skip("SKIPPED LOUDLY: bpy is not installed; run `python3 -m venv .tools/bpy && "
                    ".tools/bpy/bin/pip install bpy` (the README's test setup)")
    return BPY_PYTHON


#: The Blender process's loop: one job (a JSON line on stdin: script, argv, stdout and stderr
#: files) at a time, each after ``read_factory_settings`` (the state a fresh process starts
#: in), its exit status answered as a JSON line on the fd given as ``sys.argv[1]``.
WORKER = r'''
import json, os, runpy, sys, traceback
import bpy

answers = os.fdopen(int(sys.argv[1]), "w")
saved = os.dup(1), os.dup(2)
for line in sys.stdin:
    job = json.loads(line)
    out, err = (os.open(job[k], os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
                for k in ("stdout", "stderr"))
    os.dup2(out, 1)
    os.dup2(err, 2)
    status = 0
    try:
        bpy.ops.wm.read_factory_settings()
        sys.argv = [job["script"], *job["argv"]]
        runpy.run_path(job["script"], run_name="__main__")
    except SystemExit as exc:
        status = exc.code if isinstance(exc.code, int) else (exc.code is not None)
    except BaseException:
        traceback.print_exc()
        status = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(saved[0], 1)
    os.dup2(saved[1], 2)
    os.close(out)
    os.close(err)
    answers.write(json.dumps({"status": status}) + "\n")
    answers.flush()
'''

#: The test process's Blender processes, by ``bpy`` interpreter (closed at exit).
_WORKERS = {}


def _close_workers():
    for proc, answers in _WORKERS.values():
        proc.stdin.close()
        proc.wait(timeout=60)
        answers.close()


atexit.register(_close_workers)


def run_in_bpy(bpy_python, script, argv, folder, timeout=600):
    """``bpy_python script *argv`` run in the test process's one Blender process (as in a
    fresh one: factory settings, ``sys.argv``), as a ``CompletedProcess`` (its stdout and
    stderr from files in ``folder``)."""
    key = str(bpy_python)
    if key not in _WORKERS or _WORKERS[key][0].poll() is not None:
        read, write = os.pipe()
        proc = subprocess.Popen([key, "-c", WORKER, str(write)], pass_fds=(write,),
                                stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, text=True)
        os.close(write)
        _WORKERS[key] = proc, os.fdopen(read)
    proc, answers = _WORKERS[key]
    folder = Path(folder)
    names = {k: str(folder / f"{Path(script).stem}.{k}.txt") for k in ("stdout", "stderr")}
    proc.stdin.write(json.dumps(dict(script=str(script), argv=[str(a) for a in argv],
                                     **names)) + "\n")
    proc.stdin.flush()
    if not select.select([answers], [], [], timeout)[0]:
        proc.kill()
        raise AssertionError(f"{script} ran over {timeout} s in Blender")
    line = answers.readline()
    assert line, f"the Blender process ended (exit status {proc.wait(timeout=60)})"
    text = {k: Path(v).read_text(errors="replace") for k, v in names.items()}
    return subprocess.CompletedProcess([key, str(script), *argv], json.loads(line)["status"],
                                       text["stdout"], text["stderr"])


def cycles_render(bpy_python, script, out, size=rs.SIZE, samples=SAMPLES):
    """Run the exported ``script`` in Blender and render the shared scene to ``out`` (EXR)."""
    driver = Path(out).with_suffix(".scene.py")
    driver.write_text(SCENE)
    light = ",".join(f"{v:.17g}" for v in rs.LIGHT)
    run = run_in_bpy(bpy_python, driver, [script, out, size, samples, light, rs.IRRADIANCE],
                     driver.parent)
    assert run.returncode == 0, run.stderr[-2000:]
    import OpenEXR

    with OpenEXR.File(str(out)) as f:
        channels = f.channels()
        rgb = channels.get("RGB") or channels.get("RGBA")
        pix = np.asarray(rgb.pixels if rgb is not None else np.stack(
            [channels[c].pixels for c in "RGB"], -1), dtype=np.float64)
    return pix[..., :3]



#: The start of a build script :data:`SCENE` runs (``str.format`` with
#: ``gltf``): import the glTF, make its one mesh the active object, find its one Principled BSDF
#: (``bsdf[0]``, in the node tree ``tree``). :mod:`test_render_blender_maps` builds on it too.
IMPORT_HEAD = r'''
import json
import bpy

def build():
    bpy.ops.import_scene.gltf(filepath={gltf!r})
    mesh = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    assert len(mesh) == 1, [o.name for o in bpy.context.scene.objects]
    obj = mesh[0]
    # The importer's objects rotate by quaternion: the driver sets rotation_euler.
    obj.rotation_mode = "XYZ"
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    tree = obj.active_material.node_tree
    bsdf = [n for n in tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"]
    assert len(bsdf) == 1, [n.bl_idname for n in tree.nodes]
'''
