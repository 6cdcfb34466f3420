"""The MERL .binary reader/writer, its cell geometry, and MeasurementTable.read_merl."""

import hashlib
import os

import numpy as np
import pytest

from microfit import frames
from microfit.data import MeasurementError, MeasurementTable
from microfit.io import merl

SHAPE = (3, 90, 90, 180)


# ---------------------------------------------------------------- the reference, re-derived
# An independent numpy transcription of the MERL reference reader (BRDFRead.cpp):
# std_coords_to_half_diff_coords with its Rodrigues rotations, and the index functions with
# plain truncation. Used to check microfit.frames' convention and merl_index.


def _rodrigues(v, axis, angle):
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    axis = np.broadcast_to(axis, v.shape)
    dot = np.sum(axis * v, axis=-1, keepdims=True)
    return v * c + axis * dot * (1.0 - c) + np.cross(axis, v) * s


def _ref_half_diff(wi, wo):
    half = (wi + wo) / 2.0
    half = half / np.linalg.norm(half, axis=-1, keepdims=True)
    theta_h = np.arctan2(np.hypot(half[..., 0], half[..., 1]), half[..., 2])  # acos, accurate
    phi_h = np.arctan2(half[..., 1], half[..., 0])
    tmp = _rodrigues(wi, np.array([0.0, 0.0, 1.0]), -phi_h)
    diff = _rodrigues(tmp, np.array([0.0, 1.0, 0.0]), -theta_h)
    theta_d = np.arctan2(np.hypot(diff[..., 0], diff[..., 1]), diff[..., 2])
    phi_d = np.arctan2(diff[..., 1], diff[..., 0])
    return theta_h, phi_h, theta_d, phi_d


def _ref_index(theta_h, theta_d, phi_d):
    i = np.where(theta_h <= 0, 0, np.sqrt(theta_h / (np.pi / 2) * 90 * 90).astype(int))
    j = (theta_d / (np.pi * 0.5) * 90).astype(int)
    phi = np.where(phi_d < 0, phi_d + np.pi, phi_d)
    k = (phi / np.pi * 360 / 2).astype(int)
    return np.clip(i, 0, 89), np.clip(j, 0, 89), np.clip(k, 0, 179)


def _random_directions(n, seed):
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.0, 1.5, size=(n, 2))
    phi = rng.uniform(-np.pi, np.pi, size=(n, 2))
    s = np.sin(theta)
    w = np.stack([s * np.cos(phi), s * np.sin(phi), np.cos(theta)], axis=-1)
    return w[:, 0], w[:, 1]


def test_frames_rusinkiewicz_matches_the_merl_reference():
    wi, wo = _random_directions(2000, seed=0)
    ours = [np.asarray(a) for a in frames.rusinkiewicz_from_vectors(wi, wo)]
    ref = _ref_half_diff(wi, wo)
    for name, a, b in zip(("theta_h", "phi_h", "theta_d", "phi_d"), ours, ref):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=name)
    # and the inverse
    wi2, wo2 = frames.vectors_from_rusinkiewicz(*ref)
    np.testing.assert_allclose(np.asarray(wi2), wi, atol=1e-12)
    np.testing.assert_allclose(np.asarray(wo2), wo, atol=1e-12)


# ---------------------------------------------------------------- cell geometry


@pytest.fixture(scope="module")
def cell_dirs():
    """``merl_cell_directions`` at the lower cell edges (0) and the centres (0.5), computed once."""
    return {offset: merl.merl_cell_directions(offset=offset) for offset in (0.0, 0.5)}


def test_cell_angles_invert_the_index_formulas():
    theta_h, theta_d, phi_d = merl.merl_cell_angles()
    assert theta_h.shape == theta_d.shape == phi_d.shape == SHAPE[1:]
    i, j, k = np.indices(SHAPE[1:])
    np.testing.assert_array_equal(theta_h, (i / 90.0) ** 2 * (np.pi / 2))
    np.testing.assert_array_equal(theta_d, j / 90.0 * (np.pi / 2))
    np.testing.assert_array_equal(phi_d, k / 180.0 * np.pi)
    for offset in (0.0, 0.5):
        got = merl.merl_index(*merl.merl_cell_angles(offset=offset))
        for a, b in zip(got, (i, j, k)):
            np.testing.assert_array_equal(a, b)
    # the centres map back to their cells under the reference's plain truncation too
    got = _ref_index(*merl.merl_cell_angles(offset=0.5))
    for a, b in zip(got, (i, j, k)):
        np.testing.assert_array_equal(a, b)
    # the non-linear theta_h spacing: steps grow linearly with the index
    steps = np.diff(theta_h[:, 0, 0])
    np.testing.assert_allclose(np.diff(steps), np.pi / 2 * 2 / 90**2, rtol=1e-9)


def test_index_formula_reference_behaviour():
    i, j, k = merl.merl_index([0.0, -1.0, np.pi / 2, 10.0], [0.0, 0.5, np.pi / 2, 3.0],
                              [-np.pi / 2, -1e-3, np.pi, 0.0])
    np.testing.assert_array_equal(i, [0, 0, 89, 89])
    np.testing.assert_array_equal(j, [0, 28, 89, 89])
    np.testing.assert_array_equal(k, [90, 179, 179, 0])  # phi_d folded by +pi


@pytest.mark.parametrize("cell", [(0, 0, 0), (0, 45, 0), (0, 45, 90), (30, 0, 17),
                                  (30, 20, 45), (60, 10, 120), (89, 0, 0), (10, 60, 179)])
def test_known_cells_directions(cell, cell_dirs):
    i, j, k = cell
    th = (i / 90) ** 2 * np.pi / 2
    td = j / 90 * np.pi / 2
    pd = k / 180 * np.pi
    wi, wo = cell_dirs[0.0]
    wi, wo = wi[cell], wo[cell]
    # closed form for phi_h = 0: rotate d = (sin td cos pd, sin td sin pd, cos td) by th about y
    d = np.array([np.sin(td) * np.cos(pd), np.sin(td) * np.sin(pd), np.cos(td)])
    dm = d * [-1, -1, 1]

    def rot_y(v):
        return np.array([np.cos(th) * v[0] + np.sin(th) * v[2], v[1],
                         -np.sin(th) * v[0] + np.cos(th) * v[2]])

    np.testing.assert_allclose(wi, rot_y(d), atol=1e-15)
    np.testing.assert_allclose(wo, rot_y(dm), atol=1e-15)
    half = (wi + wo) / np.linalg.norm(wi + wo)
    np.testing.assert_allclose(half, [np.sin(th), 0.0, np.cos(th)], atol=1e-15)
    if cell == (0, 0, 0):
        np.testing.assert_array_equal(wi, [0, 0, 1])
        np.testing.assert_array_equal(wo, [0, 0, 1])


def test_cell_centres_through_directions_hit_their_cells_in_the_reference(cell_dirs):
    """Directions of cell centres, run through the reference lookup, give back the cell."""
    wi, wo = cell_dirs[0.5]
    rng = np.random.default_rng(5)
    cells = tuple(rng.integers(0, n, 500) for n in SHAPE[1:])
    th, _, td, pd = _ref_half_diff(wi[cells], wo[cells])
    for a, b in zip(_ref_index(th, td, pd), cells):
        np.testing.assert_array_equal(a, b)


# ---------------------------------------------------------------- files


@pytest.fixture(scope="module")
def merl_file(tmp_path_factory):
    """A synthetic MERL file (random stored numbers, a few invalid marks) and its bytes."""
    rng = np.random.default_rng(7)
    stored = rng.lognormal(0.0, 2.0, size=SHAPE)
    stored[:, 80:, 60:, :] = -1.0  # an invalid block, like MERL's unmeasured cells
    stored[1, 3, 4, 5] = -2.5      # one invalid cell in one channel
    payload = np.asarray(SHAPE[1:], "<i4").tobytes() + stored.astype("<f8").tobytes()
    path = tmp_path_factory.mktemp("merl") / "synthetic.binary"
    path.write_bytes(payload)
    return path, stored


def test_read_scales_and_marks_invalid(merl_file):
    path, stored = merl_file
    rgb = merl.read_merl(path)
    assert rgb.shape == SHAPE and rgb.dtype == np.float64
    scale = np.array([1 / 1500, 1.15 / 1500, 1.66 / 1500])[:, None, None, None]
    expected = stored * scale
    expected[stored < 0] = np.nan
    np.testing.assert_array_equal(rgb, expected)
    keep = merl.read_merl(path, invalid="keep")
    np.testing.assert_array_equal(keep, stored * scale)


def test_write_read_round_trip_is_exact(merl_file, tmp_path):
    path, _ = merl_file
    for invalid in ("keep", "nan"):
        rgb = merl.read_merl(path, invalid=invalid)
        out = tmp_path / f"out-{invalid}.binary"
        back = merl.write_merl(out, rgb, strict=True)
        again = merl.read_merl(out, invalid=invalid)
        assert np.array_equal(again, rgb, equal_nan=True)
        assert np.array_equal(merl.read_merl(out), back, equal_nan=True)
        # q -> q * scale is not one-to-one, so a foreign file's exact stored numbers need not
        # come back; a file written here does, byte for byte.
        out2 = tmp_path / f"again-{invalid}.binary"
        merl.write_merl(out2, again, strict=True)
        assert out2.read_bytes() == out.read_bytes()


def test_write_arbitrary_values_returns_what_reads_back(tmp_path):
    rng = np.random.default_rng(3)
    rgb = rng.lognormal(-2.0, 1.0, size=SHAPE)
    rgb[2, 0, 0, :3] = np.nan
    out = tmp_path / "a.binary"
    back = merl.write_merl(out, rgb)
    read = merl.read_merl(out)
    assert np.array_equal(read, back, equal_nan=True)
    assert np.isnan(read[2, 0, 0, :3]).all()
    finite = np.isfinite(rgb)
    # nearly all values have an exact stored form; the others are within an ulp
    assert np.mean(read[finite] == rgb[finite]) > 0.8
    np.testing.assert_allclose(read[finite], rgb[finite], rtol=2.3e-16, atol=0)
    with pytest.raises(ValueError, match="no exact stored form"):
        merl.write_merl(tmp_path / "b.binary", rgb, strict=True)
    with pytest.raises(FileExistsError):
        merl.write_merl(out, back, force=False)
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask  # as open() would, not mkstemp's 0600


def test_write_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="shape"):
        merl.write_merl(tmp_path / "x.binary", np.zeros((3, 90, 90, 90)))
    rgb = np.zeros(SHAPE)
    rgb[0, 1, 2, 3] = np.inf
    with pytest.raises(ValueError, match="infinite value at \\[channel 0, 1, 2, 3\\]"):
        merl.write_merl(tmp_path / "x.binary", rgb)
    assert not (tmp_path / "x.binary").exists()


@pytest.mark.parametrize("payload,fragment", [
    (b"", "too short"),
    (np.asarray([90, 90, 360], "<i4").tobytes() + bytes(8), "dimensions (90, 90, 360)"),
    (np.asarray([90, 90, 180], "<i4").tobytes() + bytes(80), "truncated or padded"),
])
def test_read_rejects_malformed_files(tmp_path, payload, fragment):
    path = tmp_path / "bad.binary"
    path.write_bytes(payload)
    with pytest.raises(MeasurementError, match="bad.binary: .*" + fragment.replace("(", r"\(")
                       .replace(")", r"\)")):
        merl.read_merl(path)


def test_lookup_at_cell_directions(merl_file, cell_dirs):
    path, _ = merl_file
    rgb = merl.read_merl(path)
    wi, wo = cell_dirs[0.5]
    rng = np.random.default_rng(11)
    cells = tuple(rng.integers(0, n, 300) for n in SHAPE[1:])
    got = merl.merl_lookup(rgb, wi[cells], wo[cells])
    np.testing.assert_array_equal(got, np.moveaxis(rgb[(slice(None),) + cells], 0, -1))


# ---------------------------------------------------------------- the table


def test_table_from_merl(merl_file, cell_dirs):
    path, stored = merl_file
    rgb = merl.read_merl(path)
    t = MeasurementTable.read_merl(path)
    wi, wo = cell_dirs[0.0]
    above = (wi[..., 2] > 0) & (wo[..., 2] > 0)
    valid = np.isfinite(rgb).all(axis=0)
    assert t.n_samples == (above & valid).sum()
    assert t.n_dropped == (above & ~valid).sum() > 0
    assert t.channels == ("r", "g", "b") and t.sigma is None and t.weight is None
    assert (t.cos_i > 0).all() and (t.cos_o > 0).all()
    np.testing.assert_array_equal(t.values, rgb[:, above & valid].T)
    np.testing.assert_array_equal(t.wi, wi[above & valid])
    assert t.sha256 == hashlib.sha256(path.read_bytes()).hexdigest() and t.path == str(path)
    assert 0.3 < t.n_samples / stored[0].size < 0.8  # roughly half the cells are above

    s = MeasurementTable.read_merl(path, stride=(2, 3, 4), offset=0.5)
    wi, wo = cell_dirs[0.5]
    sl = (slice(None, None, 2), slice(None, None, 3), slice(None, None, 4))
    above = (wi[sl][..., 2] > 0) & (wo[sl][..., 2] > 0)
    valid = np.isfinite(rgb[(slice(None),) + sl]).all(axis=0)
    assert s.n_samples == (above & valid).sum()
    np.testing.assert_array_equal(s.values, rgb[(slice(None),) + sl][:, above & valid].T)
    with pytest.raises(ValueError, match="stride"):
        MeasurementTable.read_merl(path, stride=0)
