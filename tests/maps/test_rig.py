"""Rig captures (``microfit.capture/2``): the reader's geometry recovers the truth of a
synthetic rig capture, and a wrong convention (flipped rows, a camera y axis pointing up, the
inverse-square falloff left out) fails the same check."""

import json
import shutil

import jax
import numpy as np
import pytest

import microfit
from data_synth.capture import main as capture_main
from data_synth.capture import write_capture
from data_synth.rig import write_rig_capture
from microfit.io.exr import read_exr_rows, write_exr
from microfit.maps import Capture, CaptureError, SolverConfig, fit_texels, read_capture
from microfit.maps.rig import RigCapture, texel_geometry

SIZE = 16
MODEL = microfit.Model(anisotropic=False, diffuse=False)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    return write_rig_capture(tmp_path_factory.mktemp("rig") / "cap", SIZE)


def _truth(path):
    return dict(np.load(path.parent / "truth.npz"))


def _fit(y, wi, wo, weight):
    res = jax.device_get(fit_texels(y, wi, wo, weight, config=SolverConfig(MODEL)))
    return (np.asarray(res.params["alpha"]).reshape(SIZE, SIZE),
            np.asarray(res.params["f0"]).reshape(SIZE, SIZE, 3), np.asarray(res.converged))


def _check(truth, alpha, f0, converged):
    """The issue's figures: alpha median relative error <= 3 %, F0 p90 <= 0.03, converged
    >= 95 %; returns ``(passes, figures)``."""
    figures = {"alpha_median": float(np.median(np.abs(alpha / truth["alpha"] - 1))),
               "f0_p90": float(np.quantile(np.abs(f0 - truth["f0"]), 0.9)),
               "converged": float(np.mean(converged))}
    ok = (figures["alpha_median"] <= 0.03 and figures["f0_p90"] <= 0.03
          and figures["converged"] >= 0.95)
    return ok, figures


def test_rig_capture_recovers_alpha_and_f0(rig):
    cap = read_capture(rig)
    assert isinstance(cap, RigCapture) and (cap.height, cap.width) == (SIZE, SIZE)
    band = cap.read_rows(0, SIZE - 1)
    assert band.wi.shape == (SIZE * SIZE, len(cap.lights), 3)  # per-texel geometry
    assert band.dropped["saturated"] > 0  # the long exposure clips, the merge copes
    assert band.dropped["outside_image"] == band.dropped["no_reading"] == 0
    ok, figures = _check(_truth(rig), *_fit(band.y, band.wi, band.wo, band.weight))
    assert ok, figures


def test_bands_read_as_the_whole(rig):
    cap = read_capture(rig)
    whole = cap.read_rows(0, SIZE - 1)
    top, bottom = cap.read_rows(0, 6), cap.read_rows(7, SIZE - 1)
    np.testing.assert_allclose(np.concatenate([top.y, bottom.y]), whole.y, rtol=1e-6)


def _flip_images(src, dst):
    """A copy of the capture whose images are upside down: what a camera whose y axis
    points up (not down) would hold under the same manifest."""
    shutil.copytree(src.parent, dst)
    doc = json.loads(src.read_text())
    for im in doc["images"]:
        file = dst / im["file"]
        pix = read_exr_rows(file, "RGB", 0, doc["camera"]["height"] - 1)[::-1]
        write_exr(file, {c: pix[:, :, i] for i, c in enumerate("RGB")}, force=True)
    return dst / src.name


@pytest.mark.parametrize("wrong", ["flipped_rows", "camera_y_up", "no_falloff"])
def test_a_wrong_convention_fails_the_check(rig, tmp_path, wrong):
    cap = read_capture(_flip_images(rig, tmp_path / "cap") if wrong == "camera_y_up" else rig)
    band = cap.read_rows(0, SIZE - 1)
    y, wi, wo, weight = band.y, band.wi, band.wo, band.weight
    if wrong == "flipped_rows":  # row 0 taken towards -y: each row gets its mirror's data
        y, wi, wo, weight = (a.reshape(SIZE, SIZE, *a.shape[1:])[::-1].reshape(a.shape)
                             for a in (y, wi, wo, weight))
    if wrong == "no_falloff":  # the BRDF handed over without dividing by I / d^2
        geo = texel_geometry(cap.target, cap.camera, cap.lights, 0, SIZE - 1)
        y = y * geo.falloff
    ok, figures = _check(_truth(rig), *_fit(y, wi, wo, weight))
    assert not ok, figures


def _edited(rig, tmp_path, change):
    doc = json.loads(rig.read_text())
    change(doc)
    shutil.copytree(rig.parent / "images", tmp_path / "images")
    path = tmp_path / "capture.json"
    path.write_text(json.dumps(doc))
    return path


def test_texels_projecting_off_the_image_are_dropped_and_counted(rig, tmp_path):
    cap = read_capture(_edited(rig, tmp_path, lambda d: d["camera"].update(
        cx=d["camera"]["cx"] + 0.3 * d["camera"]["width"])))
    band = cap.read_rows(0, SIZE - 1)
    geo = texel_geometry(cap.target, cap.camera, cap.lights, 0, SIZE - 1)
    off = (geo.u > cap.camera.width - 1).sum()
    assert 0 < off < SIZE * SIZE
    assert band.dropped["outside_image"] == off * len(cap.lights) * 3
    assert band.weight[geo.u > cap.camera.width - 1].sum() == 0


@pytest.mark.parametrize("change, message", [
    (lambda d: d["camera"].update(fx=-1.0), "camera.fx: must be a finite number > 0"),
    (lambda d: d["camera"].pop("cy"), "camera: missing 'cy'"),
    (lambda d: d["images"][3].update(light=99), "images[3].light: must be a light index"),
    (lambda d: d["target"]["to_world"][0].__setitem__(0, 2.0),
     "target.to_world: must be a rigid transform"),
    (lambda d: d["lights"][1].update(intensity=[1, 2]), "lights[1].intensity: must be a list"),
    (lambda d: d["camera"].update(width=7), "images[0]"),
])
def test_manifest_errors_name_file_and_json_path(rig, tmp_path, change, message):
    path = _edited(rig, tmp_path, change)
    with pytest.raises(CaptureError) as err:
        read_capture(path)
    assert str(err.value).startswith(str(path)) and message in str(err.value)


def test_a_v1_capture_still_reads_as_before(tmp_path):
    path = write_capture(tmp_path / "v1", 4, noise="")
    cap = read_capture(path)
    assert type(cap) is Capture and cap.read_rows(0, 3).wi.shape == (cap.n_images, 3)


def test_data_synth_capture_rig_writes_a_v2_capture(tmp_path, capsys):
    assert capture_main(["--rig", "--size", "4", "--isotropic", "--no-diffuse",
                         "-o", str(tmp_path / "c")]) == 0
    doc = json.loads((tmp_path / "c" / "capture.json").read_text())
    assert doc["format"] == "microfit.capture/2" and doc["target"]["resolution"] == [4, 4]
    assert "24 images" in capsys.readouterr().out


def _tilt(angle_deg):
    """A target -> world pose turned about the target's x axis (normal towards +y)."""
    t = np.radians(angle_deg)
    return [[1.0, 0.0, 0.0, 0.0], [0.0, np.cos(t), np.sin(t), 0.0],
            [0.0, -np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 0.0, 1.0]]


def test_texels_seen_at_grazing_angle_are_dropped_and_counted(rig, tmp_path):
    # The camera sits 35 deg off the normal on the -y side: a 52 deg tilt leaves it 3 deg
    # above the target's horizon, below MIN_VIEW_ELEVATION_DEG.
    cap = read_capture(_edited(rig, tmp_path, lambda d: d["target"].update(
        to_world=_tilt(52.0))))
    band = cap.read_rows(0, SIZE - 1)
    assert band.dropped["grazing"] > 0 and band.dropped["outside_image"] == 0
    assert band.dropped["grazing"] + band.dropped["bad_frame"] + band.dropped[
        "below_horizon"] + band.dropped["no_reading"] + band.dropped[
        "non_positive"] == band.weight.size - band.weight.sum()


def test_one_intensity_number_stands_for_every_channel(rig, tmp_path):
    doc = json.loads(rig.read_text())
    value = doc["lights"][0]["intensity"][0]
    assert doc["lights"][0]["intensity"] == [value] * 3
    cap = read_capture(_edited(rig, tmp_path, lambda d: d["lights"][0].update(
        intensity=value)))
    np.testing.assert_array_equal(cap.read_rows(0, 3).y, read_capture(rig).read_rows(0, 3).y)
