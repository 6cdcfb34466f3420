"""fit-maps as a hostile user drives it: inputs never touched, nothing half-done, nothing
adopted that is not this run's, every bad input one line and exit status 2.

Properties: the out-dir is fit-maps' own (a folder holding the capture's inputs is refused
even with --force; foreign files and a finished fit are replaced only with --force, and a
failed --force run leaves the previous fit byte for byte); checkpoints are adopted only under
the run's content identity (a checkpoint folder without run.json, an image changed with its
mtime restored, a truncated or misshapen tile: refused, and --force recovers); manifest, NPZ
and EXR readers refuse wrong types, deep nesting, empty arrays, truncated and corrupt files;
a tangent map without a normal map turns the frames; texels without a usable sample are not
reported converged. One small capture (16 x 16 texels, isotropic GGX, two tiles of 128 texels,
float64) fitted once; its program, that of test_maps_lack_of_fit.py's texels (the same
configuration and shape), goes through the suite's executable cache.
"""

import json
import os
import shutil

import numpy as np
import pytest

import microfit
from data_synth.capture import write_capture
from microfit.maps import Capture, CheckpointError, fit_maps, read_capture
from microfit.io.exr import ExrError, read_exr_rows, write_exr
from microfit.maps.run import OutDirError

MODEL = microfit.Model()
SIZE = 16
OPTIONS = dict(dtype="float64", tile_texels=128)
CLI = ["--tile-texels", "128", "--dtype", "float64", "-q"]
MAP_FILES = ("alpha.exr", "f0.exr", "objective.exr", "masks.exr", "maps.json")


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    root = tmp_path_factory.mktemp("guard")
    manifest = write_capture(root / "capture", SIZE, anisotropic=False, diffuse=False, seed=3)
    from microfit.cache import disable_persistent_cache, enable_persistent_cache

    enable_persistent_cache()  # the suite's folder: later fits here load the program
    try:
        fit_maps(manifest, root / "maps", MODEL, **OPTIONS)
    finally:
        disable_persistent_cache()
    return root, manifest


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def _stop_after_one(n, resumed, total):
    if n and not resumed:
        raise KeyboardInterrupt


def _fit(*args, **kw):
    from microfit.cache import disable_persistent_cache, enable_persistent_cache

    enable_persistent_cache()
    try:
        return fit_maps(*args, **{**OPTIONS, **kw})
    finally:
        disable_persistent_cache()


def _main(argv, capsys):
    """``(status, stderr lines)`` of an in-process ``microfit`` call."""
    from microfit.cli import main

    capsys.readouterr()
    status = main(argv)
    return status, capsys.readouterr().err.splitlines()


def _copy(fitted, tmp_path):
    root, _ = fitted
    shutil.copytree(root / "capture", tmp_path / "capture")
    return tmp_path / "capture" / "capture.json"


# ------------------------------------------------------------------ the out-dir
def test_failed_force_run_keeps_the_previous_fit(fitted, tmp_path):
    root, manifest = fitted
    out = tmp_path / "maps"
    shutil.copytree(root / "maps", out)
    before = _snapshot(out)
    with pytest.raises(KeyboardInterrupt):
        _fit(manifest, out, MODEL, force=True, progress=_stop_after_one)
    assert _snapshot(out) == before  # maps.json and every map as they were
    _fit(manifest, out, MODEL, force=True)  # resumes, then swaps the new maps in
    after = _snapshot(out)
    for name in MAP_FILES[:-1]:
        assert after[name] == before[name]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["maps"]  # no staging left
    assert not (out / ".fit-maps").exists()


def test_foreign_files_replaced_only_with_force(fitted, tmp_path, capsys):
    root, manifest = fitted
    out = tmp_path / "maps"
    out.mkdir()
    (out / "alpha.exr").write_bytes(b"somebody's image")
    (out / "notes.txt").write_text("keep me")
    status, err = _main(["fit-maps", str(manifest), "--out-dir", str(out), *CLI], capsys)
    assert status == 2 and len(err) == 1 and "not a fit-maps result" in err[0]
    assert "alpha.exr" in err[0] and (out / "alpha.exr").read_bytes() == b"somebody's image"
    assert sorted(p.name for p in out.iterdir()) == ["alpha.exr", "notes.txt"]
    with pytest.raises(OutDirError, match="not a fit-maps result"):  # the API: the same rule
        fit_maps(manifest, out, MODEL, **OPTIONS)
    _fit(manifest, out, MODEL, force=True)
    assert (out / "alpha.exr").read_bytes() == (root / "maps" / "alpha.exr").read_bytes()
    assert (out / "notes.txt").read_text() == "keep me"  # not an output: carried over


@pytest.mark.parametrize("where", ["capture folder", "its parent", "images folder"])
def test_out_dir_holding_inputs_refused_even_with_force(fitted, tmp_path, capsys, where):
    manifest = _copy(fitted, tmp_path)
    out = {"capture folder": manifest.parent, "its parent": tmp_path,
           "images folder": manifest.parent / "images"}[where]
    before = _snapshot(manifest.parent / "images")
    status, err = _main(["fit-maps", str(manifest), "--out-dir", str(out), "-f", *CLI], capsys)
    assert status == 2 and len(err) == 1 and "holds the" in err[0] and "input" in err[0]
    assert _snapshot(manifest.parent / "images") == before
    assert not (manifest.parent / ".fit-maps").exists()


def test_read_only_out_dir_is_one_line(fitted, capsys):
    _, manifest = fitted
    status, err = _main(["fit-maps", str(manifest), "--out-dir", "/proc/microfit-maps", *CLI],
                        capsys)
    assert status == 2 and len(err) == 1 and "/proc/microfit-maps" in err[0]


# ------------------------------------------------------------------ checkpoints
def test_checkpoints_without_identity_not_adopted(fitted, tmp_path):
    _, manifest = fitted
    out = tmp_path / "maps"
    with pytest.raises(KeyboardInterrupt):
        _fit(manifest, out, MODEL, progress=_stop_after_one)
    (out / ".fit-maps" / "run.json").unlink()
    with pytest.raises(CheckpointError, match="without this run's identity"):
        _fit(manifest, out, MODEL)
    doc = _fit(manifest, out, MODEL, force=True)  # discarded: fitted from scratch
    assert doc["timing"]["fitted_texels_this_run"] == SIZE * SIZE


def test_changed_image_with_its_mtime_restored_not_resumed(fitted, tmp_path):
    """Identity by content: ``cp -p`` / ``rsync -a`` keep mtimes, the digest sees bytes."""
    manifest = _copy(fitted, tmp_path)
    out = tmp_path / "maps"
    with pytest.raises(KeyboardInterrupt):
        _fit(manifest, out, MODEL, progress=_stop_after_one)
    img = manifest.parent / "images" / "img_002.exr"
    st = img.stat()
    rgb = read_exr_rows(img, "RGB", 0, SIZE - 1)
    write_exr(img, {c: 1.5 * rgb[:, :, k] for k, c in enumerate("RGB")}, force=True)
    os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns))
    with pytest.raises(CheckpointError, match="different run"):
        _fit(manifest, out, MODEL)


@pytest.mark.parametrize("damage", ["truncated", "misshapen", "not ours"])
def test_damaged_tile_refused_and_force_recovers(fitted, tmp_path, damage):
    root, manifest = fitted
    out = tmp_path / "maps"
    with pytest.raises(KeyboardInterrupt):
        _fit(manifest, out, MODEL, progress=_stop_after_one)
    (tile,) = (out / ".fit-maps").glob("tile_*.npz")
    if damage == "truncated":
        tile.write_bytes(tile.read_bytes()[:300])
    elif damage == "misshapen":
        with np.load(tile) as data:
            arrays = {k: data[k] for k in data.files}
        arrays["alpha"] = arrays["alpha"][:5]
        np.savez(tile, **arrays)
    else:
        shutil.copy(tile, out / ".fit-maps" / "tile_00007.npz")
    with pytest.raises(CheckpointError, match="tile"):
        _fit(manifest, out, MODEL)
    _fit(manifest, out, MODEL, force=True)
    for name in MAP_FILES[:-1]:
        assert (out / name).read_bytes() == (root / "maps" / name).read_bytes()


# ------------------------------------------------------------------ readers
def _edited(manifest, edit):
    doc = json.loads(manifest.read_text())
    edit(doc)
    path = manifest.parent / "edited.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("edit,words", [
    (lambda d: d["images"][1].update(light="up"), "images[1].light"),
    (lambda d: d["images"][2].update(view=[0, True, 1]), "images[2].view"),
    (lambda d: d["images"][0].update(irradiance="1"), "images[0].irradiance"),
    (lambda d: d.update(width=True), "width"),
    (lambda d: d.update(channels="RGB"), "channels"),
    (lambda d: d.update(images={"file": "x"}), "images"),
    (lambda d: d.update(normal_map=["normal.exr"]), "normal_map"),
])
def test_manifest_wrong_types_one_line(fitted, tmp_path, capsys, edit, words):
    path = _edited(_copy(fitted, tmp_path), edit)
    status, err = _main(["fit-maps", str(path), "--out-dir", str(tmp_path / "o"), *CLI], capsys)
    assert status == 2 and len(err) == 1, err
    assert "edited.json" in err[0] and words in err[0]
    assert not (tmp_path / "o").exists()


def _special_inputs(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text('{"format": "microfit.capture/1", "images": ' + "[" * 100_000
                    + "]" * 100_000 + "}")
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    notzip = tmp_path / "notzip.npz"
    notzip.write_bytes(b"\x93NUMPY not really")
    no_images = tmp_path / "no_images.npz"
    np.savez(no_images, pixels=np.zeros((0, 4, 4, 3)), lights=np.zeros((0, 3)),
             views=np.zeros((0, 3)))
    no_channels = tmp_path / "no_channels.npz"
    np.savez(no_channels, pixels=np.zeros((2, 4, 4, 0)), lights=[[0, 0, 1]] * 2,
             views=[[0, 0, 1]] * 2)
    objects = tmp_path / "objects.npz"
    np.savez(objects, pixels=np.array([[[["a"]]]], dtype=object), lights=[[0, 0, 1]],
             views=[[0, 0, 1]])
    return {"deep": (deep, "nested too deeply"), "fifo": (fifo, "FIFO"),
            "not an archive": (notzip, "not an .npz archive"),
            "0 images": (no_images, "each at least 1"),
            "0 channels": (no_channels, "each at least 1"),
            "object arrays": (objects, "not a readable .npz")}


@pytest.mark.parametrize("case", ["deep", "fifo", "not an archive", "0 images", "0 channels",
                                  "object arrays"])
def test_special_inputs_one_line(tmp_path, capsys, case):
    path, words = _special_inputs(tmp_path)[case]
    status, err = _main(["fit-maps", str(path), "--out-dir", str(tmp_path / "o"), *CLI], capsys)
    assert status == 2 and len(err) == 1, err
    assert path.name in err[0] and words in err[0]


def test_truncated_and_corrupt_images_are_errors_not_zeros(fitted, tmp_path, capsys):
    # A ZIP-compressed chunk with flipped bytes (a smooth image, so its chunks are stored
    # compressed: OpenEXR has no checksums, flipped bytes of a chunk stored raw read as
    # other numbers, which no reader can tell).
    big = tmp_path / "big.exr"
    value = np.tile(np.linspace(0.1, 1.0, 64, dtype=np.float32), (64, 1))
    write_exr(big, {"R": value})
    corrupt = bytearray(big.read_bytes())
    for i in range(len(corrupt) // 2, len(corrupt) // 2 + 40):
        corrupt[i] ^= 0x5A
    big.write_bytes(bytes(corrupt))
    with pytest.raises(ExrError, match="big.exr: rows 0..63 cannot be read"):
        read_exr_rows(big, "R", 0, 63)
    manifest = _copy(fitted, tmp_path)
    img = manifest.parent / "images" / "img_001.exr"
    blob = img.read_bytes()
    img.write_bytes(blob[: len(blob) * 2 // 3])
    capsys.readouterr()
    status, err = _main(["fit-maps", str(manifest), "--out-dir", str(tmp_path / "o"), *CLI],
                        capsys)
    assert status == 2 and len(err) == 1, err  # OpenEXR's own lines caught too
    assert "img_001.exr" in err[0] and "truncated or corrupt" in err[0]


@pytest.mark.parametrize("address", ["nohost", "host:0", "host:99999", "a b:1234", ":1234"])
def test_bad_coordinator_one_line(fitted, tmp_path, capsys, address):
    _, manifest = fitted
    status, err = _main(["fit-maps", str(manifest), "--out-dir", str(tmp_path / "o"),
                         "--coordinator", address, "--num-processes", "2", "--process-id", "0",
                         *CLI], capsys)
    assert status == 2 and len(err) == 1 and "--coordinator" in err[0]


# ------------------------------------------------------------------ silent wrong answers
def test_tangent_map_without_normal_map_turns_the_frames(fitted, tmp_path):
    """Tangents along the base y axis: local x is base y, so local wi = (l_y, -l_x, l_z)."""
    manifest = _copy(fitted, tmp_path)
    tangent = np.zeros((SIZE, SIZE, 3), np.float32)
    tangent[..., 1] = 1.0
    write_exr(manifest.parent / "tangent.exr", {c: tangent[..., k] for k, c in
                                                enumerate("XYZ")})
    path = _edited(manifest, lambda d: d.update(tangent_map="tangent.exr"))
    cap = read_capture(path)
    band = cap.read_rows(0, 0)
    lights = np.stack([im.light for im in cap.images])
    assert band.wi.shape == (SIZE, cap.n_images, 3)
    expected = np.stack([lights[:, 1], -lights[:, 0], lights[:, 2]], axis=-1)
    np.testing.assert_allclose(band.wi[3], expected, atol=1e-6)


def test_texels_without_usable_samples_are_not_converged(fitted, tmp_path):
    root, manifest = fitted
    cap = read_capture(manifest)
    pixels = np.stack([read_exr_rows(im.file, cap.channels, 0, SIZE - 1) for im in cap.images])
    pixels[:, 2, 5, :] = np.nan  # texel (2, 5): nothing usable
    pixels[:, 6, 1, :] = 0.0  # texel (6, 1): all non-positive
    arrays = Capture.from_arrays(pixels, [im.light for im in cap.images],
                                 [im.view for im in cap.images])
    doc = _fit(arrays, tmp_path / "maps", MODEL)
    assert doc["summary"]["unfitted"] == 2
    masks = read_exr_rows(tmp_path / "maps" / "masks.exr", ["converged", "identifiable"], 0,
                          SIZE - 1)
    err = read_exr_rows(tmp_path / "maps" / "alpha.exr", ["stderr.Y"], 0, SIZE - 1)[..., 0]
    for r, c in ((2, 5), (6, 1)):
        assert masks[r, c, 0] == 0 and masks[r, c, 1] == 0 and np.isnan(err[r, c])
    assert np.isfinite(err).sum() == SIZE * SIZE - 2
    assert doc["summary"]["converged"] <= SIZE * SIZE - 2


def test_wrote_line_escapes_the_out_dir(fitted, tmp_path, capsys):
    """A terminal escape in --out-dir reaches stdout escaped, as ``fit`` prints it."""
    from microfit.cli import main

    _, manifest = fitted
    out = tmp_path / "m\x1b[2Jx"
    capsys.readouterr()
    assert main(["fit-maps", str(manifest), "--out-dir", str(out), *CLI[:-1]]) == 0
    printed = capsys.readouterr().out
    assert "\x1b" not in printed and "\\x1b[2Jx/maps.json" in printed
