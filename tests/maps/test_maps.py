"""microfit.maps end to end on synthetic captures on disk: recovery and calibrated stderr maps,
masks where the data do not identify the parameters, dropped samples counted, resume after an
interruption, the fit-maps command (progress bar, one-line errors), two CPU devices and two
processes.

Two captures of 32 x 32 texels, each fitted in tiles of 256 texels (8 rows: four tiles of
one compiled shape per model): anisotropic GGX + diffuse (``fitted``), and isotropic GGX +
diffuse with a normal map whose tilted region is an unresolvable mirror (``tilted``).
"""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from maps_cases import (assert_calibrated, masks, tilted_truth, unresolved_region,
                        z_coverage)

import microfit
from data_synth.capture import truth_maps, write_capture
from microfit.maps import fit_maps
from microfit.io.exr import read_exr_rows, write_exr

MODEL = microfit.Model(anisotropic=True, diffuse=True)
ISO = microfit.Model(diffuse=True)
SIZE = 32
OPTIONS = dict(dtype="float32", tile_texels=256)
MAP_FILES = ("alpha_x", "alpha_y", "rotation", "f0", "diffuse_albedo", "objective", "masks")


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    root = tmp_path_factory.mktemp("maps")
    manifest = write_capture(root / "capture", SIZE, seed=1)
    doc = fit_maps(manifest, root / "maps", MODEL, **OPTIONS)
    return root, manifest, doc


@pytest.fixture(scope="module")
def tilted(tmp_path_factory):
    """The isotropic capture with a tilted mirror region (normal map), one NaN pixel and one
    negative pixel, fitted with the isotropic model."""
    root = tmp_path_factory.mktemp("tilted")
    truth, normals = tilted_truth(SIZE, truth_maps(SIZE, anisotropic=False))
    manifest = write_capture(root / "capture", SIZE, anisotropic=False, seed=2, truth=truth,
                             normals=normals)
    img = root / "capture" / "images" / "img_003.exr"
    rgb = read_exr_rows(img, "RGB", 0, SIZE - 1)
    rgb[20, 3, :] = np.nan  # an untilted texel: 3 samples non-finite
    rgb[20, 4, 1] = -1.0  # 1 sample non-positive
    write_exr(img, {c: rgb[:, :, k] for k, c in enumerate("RGB")}, force=True)
    from microfit.fitting import disable_persistent_cache, enable_persistent_cache

    # Into the suite's $MICROFIT_CACHE_DIR: the two fit-maps processes of
    # test_two_processes_write_the_maps_of_one load this program instead of compiling it.
    enable_persistent_cache()
    try:
        doc = fit_maps(manifest, root / "maps", ISO, **OPTIONS)
    finally:
        disable_persistent_cache()
    return root, manifest, doc, truth, normals


def test_anisotropic_maps_recover_the_truth_within_noise(fitted):
    """Where the data identify every parameter (the brushed region) the fit converges and is
    identified; every map is within noise of the truth."""
    root, _, doc = fitted
    truth = dict(np.load(root / "capture" / "truth.npz"))
    assert doc["summary"]["texels"] == SIZE * SIZE and doc["format"] == "microfit.maps/1"
    converged, identifiable = masks(root / "maps", SIZE)
    brushed = truth["alpha_x"] != truth["alpha_y"]
    assert converged[brushed].mean() >= 0.95 and identifiable[brushed].mean() >= 0.98
    assert_calibrated(z_coverage(root / "maps", truth, MODEL, np.ones((SIZE, SIZE), bool)))


def test_isotropic_maps_and_masks_where_the_lobe_is_missed(tilted):
    """Where every light/view pair misses the specular lobe (a mirror tilted 60 deg: half
    vectors >= 46 deg off its normal, only the lobe's tail is seen) the masks say so; the
    other texels converge, are identified and are within noise of the truth."""
    root, _, _, truth, _ = tilted
    converged, identifiable = masks(root / "maps", SIZE)
    region = unresolved_region(SIZE)
    trusted = converged & identifiable
    assert trusted[~region].mean() >= 0.97
    assert trusted[region].mean() <= 0.05
    assert_calibrated(z_coverage(root / "maps", truth, ISO, ~region))


def test_dropped_samples_are_counted(tilted):
    """Pairs below a tilted texel's horizon, a NaN pixel and a negative pixel: dropped,
    and counted by reason in maps.json."""
    _, _, doc, _, normals = tilted
    from data_synth.capture import capture_directions, local_frames

    lights, views = capture_directions()
    frames = local_frames(normals)
    below = ((frames @ lights.T)[:, 2] <= 0) | ((frames @ views.T)[:, 2] <= 0)  # (T, M)
    assert doc["source"]["dropped_samples"] == {
        "non_finite": 3, "non_positive": 1, "below_horizon": 3 * int(below.sum()),
        "bad_frame": 0}
    assert below.any()


def test_interrupted_run_resumes_to_the_same_bytes(fitted, tmp_path):
    root, manifest, _ = fitted
    out = tmp_path / "maps"
    calls = []

    def stop_after_two(n, resumed, total):
        calls.append(n)
        if len(calls) == 3:  # the start (n = 0), then two tiles
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit_maps(manifest, out, MODEL, progress=stop_after_two, **OPTIONS)
    assert not (out / "maps.json").exists() and not list(out.glob("*.exr"))
    assert len(list((out / ".fit-maps").glob("tile_*.npz"))) == 2
    resumed = []
    doc = fit_maps(manifest, out, MODEL, progress=lambda *a: resumed.append(a), **OPTIONS)
    assert doc["timing"]["fitted_texels_this_run"] == 2 * 256  # only the missing tiles
    total = SIZE * SIZE  # the resumed tiles first, then the start, then the fitted tiles
    assert resumed == [(256, True, total)] * 2 + [(0, False, total)] + [(256, False, total)] * 2
    for name in MAP_FILES:
        assert (out / f"{name}.exr").read_bytes() == (root / "maps" / f"{name}.exr").read_bytes()
    assert not (out / ".fit-maps").exists()


def test_other_runs_checkpoints_are_refused(fitted, tmp_path):
    from microfit.maps import CheckpointError

    root, manifest, _ = fitted
    out = tmp_path / "maps"

    def stop(*_):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit_maps(manifest, out, MODEL, progress=stop, **OPTIONS)
    with pytest.raises(CheckpointError, match="different run"):
        fit_maps(manifest, out, MODEL, steps=5, **OPTIONS)


def test_a_changed_normal_map_is_not_resumed(tilted, tmp_path):
    """The checkpoints are keyed by the frame maps as well as the images."""
    import shutil

    from microfit.maps import CheckpointError

    root, _, _, _, normals = tilted
    shutil.copytree(root / "capture", tmp_path / "capture")
    manifest, out = tmp_path / "capture" / "capture.json", tmp_path / "maps"

    def stop_after_one(n, resumed, total):
        if n:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit_maps(manifest, out, ISO, progress=stop_after_one, **OPTIONS)
    flat = np.zeros_like(normals)
    flat[..., 2] = 1.0
    write_exr(tmp_path / "capture" / "normal.exr", {c: flat[..., k] for k, c in
                                                     enumerate("XYZ")}, force=True)
    with pytest.raises(CheckpointError, match="different run"):
        fit_maps(manifest, out, ISO, **OPTIONS)


def test_fit_maps_command(fitted, tmp_path, capsys, monkeypatch):
    """Same maps as the API; a tqdm bar with texels/s and the ETA on a terminal; a finished
    fit is not overwritten; bad input is one line naming the file, exit status 2."""
    from microfit.cli import main

    root, manifest, _ = fitted
    out = tmp_path / "cli"
    args = ["fit-maps", str(manifest), "--out-dir", str(out), "--anisotropic", "--diffuse",
            "--tile-texels", "256"]
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert main(args) == 0
    err = capsys.readouterr().err
    assert re.search(r"fit-maps: 100%.*1\.02k/1\.02k \[\d\d:\d\d<\d\d:\d\d, .*texel/s\]",
                     err), err[-500:]
    assert json.loads((out / "maps.json").read_text())["complete"] is True
    assert (out / "f0.exr").read_bytes() == (root / "maps" / "f0.exr").read_bytes()
    assert main(args) == 2  # a finished fit is not overwritten without --force
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "maps.json: a finished fit is already there" in err
    assert main(["fit-maps", str(tmp_path / "none.json"), "--out-dir", str(out)]) == 2
    assert "none.json: capture manifest not found" in capsys.readouterr().err
    doc = json.loads(manifest.read_text())
    doc["images"][7]["file"] = "images/gone.exr"
    edited = manifest.parent / "edited.json"  # beside the images it names
    edited.write_text(json.dumps(doc))
    assert main(["fit-maps", str(edited), "--out-dir", str(tmp_path / "other")]) == 2
    edited.unlink()
    assert not (tmp_path / "other").exists()  # nothing written
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "edited.json: images[7]" in err and "gone.exr" in err


def test_resumed_run_bar_starts_at_the_checkpointed_texels(fitted, tmp_path, capsys,
                                                          monkeypatch):
    """The bar of a resumed fit-maps starts at the texels already checkpointed (its rate and
    ETA count only the texels this run fits)."""
    from microfit.cli import main

    _, manifest, _ = fitted
    out = tmp_path / "maps"

    def stop_after_one(n, resumed, total):
        if n:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit_maps(manifest, out, MODEL, progress=stop_after_one, **OPTIONS)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert main(["fit-maps", str(manifest), "--out-dir", str(out), "--anisotropic",
                 "--diffuse", "--tile-texels", "256"]) == 0
    err = capsys.readouterr().err
    assert re.search(r"fit-maps:  25%.* 256/1\.02k \[00:00<\?", err), err[-500:]
    assert "1.02k/1.02k" in err


def _run_cli(args, env, **kw):
    cmd = [sys.executable, "-m", "microfit.cli", "fit-maps", *map(str, args), "-q"]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **kw)


def test_two_devices_give_the_same_maps(tilted, tmp_path):
    """fit-maps with the texel axis split over two CPU devices: the same masks, and the same
    maps to within 1 % of their standard errors where the texels are identified (XLA:CPU
    compiles the two-partition program differently: last-bit differences, amplified by an
    ill-conditioned texel's normal equations)."""
    root, manifest, _, _, _ = tilted
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    proc = _run_cli([manifest, "--out-dir", tmp_path / "two", "--diffuse", "--tile-texels",
                     256], env)
    _, err = proc.communicate(timeout=400)
    assert proc.returncode == 0, err[-2000:]
    doc = json.loads((tmp_path / "two" / "maps.json").read_text())
    assert doc["solver"]["devices"] == 2
    one_c, one_i = masks(root / "maps", SIZE)
    two_c, two_i = masks(tmp_path / "two", SIZE)
    trusted = one_c & one_i
    np.testing.assert_array_equal((two_c & two_i)[~unresolved_region(SIZE)],
                                  trusted[~unresolved_region(SIZE)])
    for name in ("alpha", "f0", "diffuse_albedo"):
        chans = list("RGB") if name != "alpha" else ["Y"]
        one, two = ([read_exr_rows(folder / f"{name}.exr", names, 0, SIZE - 1)[trusted]
                     for names in (chans, [f"stderr.{c}" for c in chans])]
                    for folder in (root / "maps", tmp_path / "two"))
        # 1 % of the stderr, or float32's last bits where a colour is held on its bound
        # (no stderr there: NaN in the map, the value itself on the bound in both).
        diff = np.abs(two[0] - one[0])
        bound = np.nan_to_num(0.01 * one[1], nan=0.0) + 1e-6
        assert np.all(diff <= bound), (name, float(np.max(diff - bound)))
        np.testing.assert_allclose(two[1], one[1], rtol=1e-3, err_msg=name)  # NaN == NaN


def test_two_processes_write_the_maps_of_one(tilted, tmp_path):
    """Two processes on 127.0.0.1 (jax.distributed), each fitting its own tiles into the
    shared folder: the same maps, byte for byte, as one process."""
    import socket

    root, manifest, _, _, _ = tilted
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "dist"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    procs = [_run_cli([manifest, "--out-dir", out, "--diffuse", "--tile-texels", 256,
                       "--coordinator", f"127.0.0.1:{port}", "--num-processes", 2,
                       "--process-id", i], env) for i in (0, 1)]
    for p in procs:
        _, err = p.communicate(timeout=400)
        assert p.returncode == 0, err[-2000:]
    assert json.loads((out / "maps.json").read_text())["solver"]["processes"] == 2
    for name in ("alpha", "f0", "diffuse_albedo", "masks", "objective"):
        assert (out / f"{name}.exr").read_bytes() == (root / "maps" / f"{name}.exr").read_bytes()
