"""Calibration of the stderr maps with the Beckmann NDF (GGX: tests/maps/test_maps.py): every map of
a synthetic Beckmann capture within noise of the truth, anisotropic with a diffuse lobe, and
isotropic on a bare metal (no diffuse: its diffuse map is GGX's test's), where many samples
of the smooth region lie under the log floor.

Captures of 32 x 32 texels rendered in memory (``data_synth.capture.render_capture``, the
pixels ``data-synth capture --ndf beckmann`` writes), fitted by :func:`microfit.maps.fit_maps`
in tiles of 256 texels (one compiled shape per model). Figures per map and region over 2,304
texels: ``python -m benchmarks.bench_maps_calibration``.
"""

import numpy as np
import pytest
from maps_cases import assert_calibrated, masks, z_coverage

import microfit
from data_synth.capture import render_capture
from microfit.maps import Capture, fit_maps

SIZE = 32
OPTIONS = dict(dtype="float32", tile_texels=256)


def _fit(tmp_path_factory, name, model, **capture):
    cap = render_capture(SIZE, ndf=model.ndf, anisotropic=model.anisotropic,
                         diffuse=model.diffuse, seed=5, **capture)
    out = tmp_path_factory.mktemp(name)
    fit_maps(Capture.from_arrays(cap.pixels, cap.lights, cap.views), out, model, **OPTIONS)
    return out, cap.truth


@pytest.fixture(scope="module")
def bare(tmp_path_factory):
    """Isotropic Beckmann on a bare metal (no diffuse lobe)."""
    model = microfit.Model(ndf="beckmann")
    return (model, *_fit(tmp_path_factory, "bare", model))


def test_beckmann_anisotropic_maps_within_noise_of_the_truth(tmp_path_factory):
    model = microfit.Model(ndf="beckmann", anisotropic=True, diffuse=True)
    out, truth = _fit(tmp_path_factory, "beckmann", model)
    converged, identifiable = masks(out, SIZE)
    brushed = truth["alpha_x"] != truth["alpha_y"]  # the data identify the rotation too
    assert converged[brushed].mean() >= 0.95 and identifiable[brushed].mean() >= 0.98
    assert_calibrated(z_coverage(out, truth, model, np.ones((SIZE, SIZE), bool)))


def test_beckmann_isotropic_maps_within_noise_of_the_truth(bare):
    model, out, truth = bare
    converged, identifiable = masks(out, SIZE)
    assert (converged & identifiable).mean() >= 0.98
    assert_calibrated(z_coverage(out, truth, model, np.ones((SIZE, SIZE), bool)))


def test_beckmann_calibrated_where_the_floor_binds(bare):
    """Beckmann's tail (exp(-tan^2 / alpha^2)) puts a smooth bare texel's far samples under
    the log floor, where the residual is 0 whatever the noise; counted as whole degrees of
    freedom they shrank the smooth region's stderr (f0 |z| < 2 for 0.86-0.88 of its texels
    before 3f019ca; now each counts by (y / (y + eps))^2)."""
    model, out, truth = bare
    rows, cols = np.indices((SIZE, SIZE))
    for region in ((rows < 16) & (cols < 16), (rows < 16) & (cols >= 16),
                   (rows >= 16) & (cols < 16), (rows >= 16) & (cols >= 16)):
        assert_calibrated(z_coverage(out, truth, model, region))
