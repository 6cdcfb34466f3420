"""data-synth capture and microfit.maps.read_capture: files, manifest, errors, dropped samples."""

import json

import numpy as np
import pytest

from data_synth.capture import capture_directions, truth_maps, write_capture
from data_synth.cli import main as synth_main
from microfit.maps import Capture, CaptureError, read_capture
from microfit.io.exr import read_exr_rows, write_exr


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    folder = tmp_path_factory.mktemp("capture")
    assert synth_main(["capture", "--size", "8", "-o", str(folder), "--seed", "3"]) == 0
    return folder


def test_capture_files_and_truth(capture):
    doc = json.loads((capture / "capture.json").read_text())
    assert doc["format"] == "microfit.capture/1" and (doc["width"], doc["height"]) == (8, 8)
    assert len(doc["images"]) == len(capture_directions()[0]) == 32
    truth = np.load(capture / "truth.npz")
    assert truth["f0"].shape == (8, 8, 3)
    # The regions: rough, smooth, brushed (anisotropic and rotated), medium.
    assert truth["alpha_x"][0, 0] == 0.25 and truth["alpha_x"][0, -1] == 0.06
    assert truth["alpha_x"][-1, 0] > truth["alpha_y"][-1, 0] and truth["rotation"][-1, 0] > 0
    for entry in doc["images"]:
        assert entry["light"][2] > 0 and entry["view"][2] > 0


def test_capture_refuses_to_overwrite(capture, capsys):
    assert synth_main(["capture", "--size", "8", "-o", str(capture)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already exists" in err


def test_read_rows_gives_the_brdf(capture):
    """Pixels are f cos(theta_i) E: the reader divides both out (noise-free check)."""
    import jax

    import microfit

    cap = read_capture(capture / "capture.json")
    band = cap.read_rows(2, 3)
    assert band.y.shape == (16, 32, 3) and band.wi.shape == (32, 3)
    truth = {k: v[2:4].reshape(16, *v.shape[2:]) for k, v in truth_maps(8).items()}
    model = microfit.Model(anisotropic=True, diffuse=True)
    with jax.enable_x64(True):
        f = np.asarray(jax.vmap(lambda p: model.eval(p, band.wi, band.wo))(truth))
    ratio = band.y / f  # 2 % log-normal noise
    assert np.abs(np.log(ratio)).max() < 0.15 and abs(np.log(ratio).mean()) < 0.01


def test_npz_form_matches_the_exr_stack(capture, tmp_path):
    cap = read_capture(capture / "capture.json")
    pixels = np.stack([read_exr_rows(im.file, "RGB", 0, 7) for im in cap.images])
    lights = np.stack([im.light for im in cap.images])
    views = np.stack([im.view for im in cap.images])
    np.savez(tmp_path / "cap.npz", pixels=pixels, lights=lights, views=views)
    other = read_capture(tmp_path / "cap.npz")
    np.testing.assert_array_equal(other.read_rows(0, 7).y, cap.read_rows(0, 7).y)


def test_frames_from_a_normal_map():
    """A tilted normal: local directions are the base-frame ones in the texel's frame."""
    rng = np.random.default_rng(0)
    pixels = rng.uniform(0.1, 1.0, (2, 1, 2, 3))
    lights = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    views = np.array([[0.0, 0.0, 1.0], [0.0, 0.6, 0.8]])
    tilt = np.array([np.sin(0.3), 0.0, np.cos(0.3)])
    normals = np.array([[[0.0, 0.0, 1.0], tilt]])
    cap = Capture.from_arrays(pixels, lights, views, normals=normals)
    band = cap.read_rows(0, 0)
    np.testing.assert_allclose(band.wi[0], lights, atol=1e-7)
    np.testing.assert_allclose(band.wi[1, :, 2], lights @ tilt, atol=1e-7)
    np.testing.assert_allclose(band.y[1], pixels[:, 0, 1] / (lights @ tilt)[:, None], rtol=1e-6)


def _manifest(folder, **changes):
    doc = json.loads((folder / "capture.json").read_text())
    doc.update(changes)
    return doc


@pytest.mark.parametrize("change,message", [
    (lambda d: d["images"][3].update(file="images/nope.exr"), "nope.exr: image file not found"),
    (lambda d: d["images"][5].update(light=[0.0, 0.3, -0.2]), "images[5].light: "
     "light direction"),
    (lambda d: d.update(width=9), "is 8 x 8, the manifest says 9 x 8"),
    (lambda d: d.update(format="something/1"), "not a capture manifest"),
    (lambda d: d.update(channels=["R", "G", "Q"]), "lacks channel(s) Q"),
])
def test_manifest_errors_name_file_and_problem(capture, change, message):
    doc = _manifest(capture)
    change(doc)
    path = capture / "edited.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(CaptureError) as info:
        read_capture(path)
    assert str(path) in str(info.value) and message in str(info.value)


def test_bad_json_names_line_and_column(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"format": "microfit.capture/1",\n "width": }')
    with pytest.raises(CaptureError, match=r"bad.json: not valid JSON .*line 2, column 11"):
        read_capture(path)


def test_non_finite_pixels_are_dropped_and_counted(capture, tmp_path):
    import shutil

    folder = tmp_path / "c"
    shutil.copytree(capture, folder)
    img = folder / "images" / "img_004.exr"
    rgb = read_exr_rows(img, "RGB", 0, 7)
    rgb[1, 2, 0] = np.nan
    rgb[1, 3, :] = np.inf
    rgb[0, 0, 1] = -1.0
    write_exr(img, {c: rgb[:, :, k] for k, c in enumerate("RGB")}, force=True)
    band = read_capture(folder / "capture.json").read_rows(0, 1)
    assert band.dropped == {"non_finite": 4, "non_positive": 1, "below_horizon": 0,
                            "bad_frame": 0}
    assert band.weight[8 + 2, 4, 0] == 0 and band.weight[8 + 2, 4, 1] == 1
    assert band.weight.sum() == band.weight.size - 5


def test_pairs_below_a_tilted_horizon_are_dropped_and_counted():
    """A normal tilted 80 deg: pairs below the texel's horizon are dropped as such whatever
    their pixel holds (0 here, as a renderer writes), the others kept; a zero normal gives
    no frame: all its samples dropped and counted as such."""
    lights = np.array([[0.0, 0.0, 1.0], [0.0, -0.6, 0.8], [0.0, 0.6, 0.8]])
    views = np.array([[0.0, 0.0, 1.0], [0.0, 0.6, 0.8], [0.0, 0.6, 0.8]])
    tilt = np.array([0.0, np.sin(1.4), np.cos(1.4)])
    normals = np.array([[[0.0, 0.0, 1.0], tilt, [0.0, 0.0, 0.0]]])
    pixels = np.full((3, 1, 3, 3), 0.5)
    pixels[1, 0, 1] = 0.0  # light 1 is below the tilted texel's horizon
    band = Capture.from_arrays(pixels, lights, views, normals=normals).read_rows(0, 0)
    assert band.dropped == {"non_finite": 0, "non_positive": 0, "below_horizon": 3,
                            "bad_frame": 9}
    np.testing.assert_array_equal(band.weight[1, :, 0], [1, 0, 1])
    assert band.weight[0].all() and not band.weight[2].any()
    assert np.isfinite(band.y).all() and np.isfinite(band.wi).all()


def test_normal_map_errors_name_the_file(capture):
    doc = _manifest(capture, normal_map="normals/missing.exr")
    path = capture / "with_normals.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(CaptureError, match=r"with_normals.json: normal_map: .*missing.exr: "
                       "image file not found"):
        read_capture(path)
    doc["normal_map"] = "images/img_000.exr"  # an RGB image, not X, Y, Z
    path.write_text(json.dumps(doc))
    with pytest.raises(CaptureError, match=r"normal_map .*img_000.exr lacks channel\(s\) X, "
                       "Y, Z"):
        read_capture(path)


def test_capture_options(tmp_path):
    """--ndf, --isotropic, --no-diffuse: the manifest's truth model and the truth maps say so."""
    out = tmp_path / "c"
    assert synth_main(["capture", "--size", "4", "-o", str(out), "--ndf", "beckmann",
                       "--isotropic", "--no-diffuse", "--noise", ""]) == 0
    doc = json.loads((out / "capture.json").read_text())
    assert doc["truth"]["model"] == {"ndf": "beckmann", "anisotropic": False,
                                     "masking": "smith-correlated", "fresnel": "schlick",
                                     "diffuse": False}
    truth = np.load(out / "truth.npz")
    assert "diffuse_albedo" not in truth.files
    np.testing.assert_array_equal(truth["alpha"], truth["alpha_x"])
    np.testing.assert_array_equal(truth["alpha_y"], truth["alpha_x"])
    assert not truth["rotation"].any()


def test_exr_written_by_bands_reads_as_written_whole(tmp_path):
    """The maps writer's band-by-band EXR: the same pixels and attributes as one whole write;
    bands that do not cover the image raise and leave no file behind."""
    from microfit.io.exr import exr_info, write_exr_bands

    rng = np.random.default_rng(2)
    a, b = rng.random((37, 5)), rng.random((37, 5))
    attrs = {"microfit:parameter": "alpha"}
    write_exr(tmp_path / "whole.exr", {"Y": a, "stderr.Y": b}, attributes=attrs)
    write_exr_bands(tmp_path / "bands.exr", 37, 5,
                    ({"Y": a[i:i + 16], "stderr.Y": b[i:i + 16]} for i in range(0, 37, 16)),
                    attributes=attrs)
    np.testing.assert_array_equal(read_exr_rows(tmp_path / "bands.exr", ["Y", "stderr.Y"], 0, 36),
                                  read_exr_rows(tmp_path / "whole.exr", ["Y", "stderr.Y"], 0, 36))
    assert exr_info(tmp_path / "bands.exr")[3]["microfit:parameter"] == b"alpha"
    with pytest.raises(ValueError, match="bands cover 32 of 37 rows"):
        write_exr_bands(tmp_path / "short.exr", 37, 5, ({"Y": a[i:i + 16]} for i in (0, 16)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bands.exr", "whole.exr"]
