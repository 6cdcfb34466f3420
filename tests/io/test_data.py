"""MeasurementTable: CSV reading and validation, from_arrays, derived tables, writing."""

import os
import pickle
import warnings
from pathlib import Path

import numpy as np
import pytest

from microfit.data import MeasurementError, MeasurementTable, MeasurementWarning

CORPUS = Path(__file__).parent.parent / "data" / "malformed"

# file name -> (line, column, fragment of the message); line/column None when the error is
# about the whole file. Every message must also name the file.
MALFORMED = {
    "empty.csv": (None, None, "empty file: no header row"),
    "comments_only.csv": (None, None, "no header row (only comments)"),
    "header_only.csv": (2, None, "no data rows after the header"),
    "no_header.csv": (2, None, "no header row: the first line that is not a comment"),
    "missing_column.csv": (2, "phi_o", "missing column phi_o"),
    "partial_rgb.csv": (1, "b", "missing column b"),
    "unknown_column.csv": (1, "red", "unknown column (did you mean 'r'?)"),
    "both_directions.csv": (1, "wi_x", "directions given both as angles"),
    "no_directions.csv": (2, None, "missing direction columns"),
    "rgb_and_value.csv": (1, "value", "values given both as r, g, b and as value"),
    "sigma_and_weight.csv": (1, "weight", "give sigma or weight, not both"),
    "sigma_rgb_with_value.csv": (1, "sigma_r", "with a monochrome value column"),
    "duplicate_column.csv": (1, "g", "duplicate column (positions 6 and 8)"),
    "empty_column_name.csv": (1, None, "empty column name at position 8"),
    "semicolon_delimiter.csv": (2, None, "columns must be separated by commas, not semicolons"),
    "bad_units_directive.csv": (1, None, "bad value 'degrees' in the '# units:' directive"),
    "bad_quantity_directive.csv": (1, None, "expected one of brdf, brdf_cos"),
    "conflicting_directives.csv": (4, None, "conflicting '# units:' directives"),
    "not_utf8.csv": (3, None, "not UTF-8 text (byte 0xff)"),
    "non_numeric.csv": (5, "g", "not a number: 'abc'"),
    "inline_comment.csv": (2, "b", "comments must be whole lines"),
    "empty_cell.csv": (3, "r", "empty cell"),
    "empty_cell_trailing.csv": (3, "b", "empty cell"),
    "ragged_short.csv": (3, "b", "ragged row: 6 cells, the header has 7; missing b"),
    "ragged_long.csv": (3, "b", "ragged row: 8 cells, the header has 7 (extra: '0.4'"),
    "nan_value.csv": (5, "g", "not a finite number: nan"),
    "inf_value.csv": (3, "r", "not a finite number: inf"),
    "negative_value.csv": (4, "b", "negative BRDF value -0.25"),
    "zero_sigma.csv": (3, "sigma_g", "sigma must be > 0, got 0"),
    "negative_sigma.csv": (2, "sigma", "sigma must be > 0, got -0.01"),
    "negative_weight.csv": (3, "weight", "weight must be >= 0, got -2"),
    "zero_weights.csv": (1, "weight", "all weights are zero"),
    "below_horizon_angle.csv": (3, "theta_o", "at or below the horizon: theta = 95 degrees"),
    "at_horizon_angle.csv": (2, "theta_o", "at or below the horizon: theta = 90 degrees"),
    "negative_theta.csv": (2, "theta_i", "negative polar angle -10"),
    "below_horizon_vector.csv": (3, "wo_z", "at or below the horizon: wo_z = -0.8"),
    "non_unit_vector.csv": (3, "wo_x", "not a unit vector: (wo_x, wo_y, wo_z) = (0.6, 0, 0.81)"),
    "radians_implied_degrees.csv": (
        1, "theta_i", "no '# units:' directive, so they are read as degrees; declare '# units: rad'"
    ),
    "radians_declared_degrees.csv": (1, "theta_i", "angles look like radians"),
    "degrees_declared_radians.csv": (1, "theta_i", "angles look like degrees: 2 of 2 rows"),
    "below_horizon_radians.csv": (
        5, "theta_o", "theta = 1.7 radians (must be < pi/2); if the angles are degrees, declare"
    ),
}


def test_corpus_is_complete():
    assert sorted(p.name for p in CORPUS.glob("*.csv")) == sorted(MALFORMED)
    assert len(MALFORMED) >= 15


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_csv_message(name):
    line, column, fragment = MALFORMED[name]
    path = CORPUS / name
    with pytest.raises(MeasurementError) as info:
        MeasurementTable.read_csv(path)
    err = info.value
    msg = str(err)
    assert isinstance(err, ValueError)
    assert msg.startswith(str(path)), msg
    assert fragment in msg, msg
    assert err.line == line and err.column == column, msg
    if line is not None:
        assert f", line {line}" in msg
    if column is not None:
        assert f"column '{column}'" in msg
    # The message is one line and no traceback from numpy is chained to it.
    assert "\n" not in msg
    assert err.__suppress_context__ or err.__context__ is None


@pytest.mark.parametrize("name", ["missing_column.csv", "ragged_short.csv", "non_numeric.csv",
                                  "radians_implied_degrees.csv", "degrees_declared_radians.csv",
                                  "both_directions.csv", "empty.csv"])
def test_structural_problems_raise_even_with_drop_invalid(name):
    with pytest.raises(MeasurementError):
        MeasurementTable.read_csv(CORPUS / name, drop_invalid=True)


def test_error_pickles():
    err = MeasurementError("bad", path="f.csv", line=3, column="r", value="x")
    back = pickle.loads(pickle.dumps(err))
    assert str(back) == str(err) == "f.csv, line 3, column 'r': bad"
    assert (back.line, back.column, back.value) == (3, "r", "x")


# --------------------------------------------------------------------- good files


def _random_table(n=40, channels=3, seed=1, sigma=False, weight=False):
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.05, 1.4, size=(n, 2))
    phi = rng.uniform(-np.pi, np.pi, size=(n, 2))
    s = np.sin(theta)
    w = np.stack([s * np.cos(phi), s * np.sin(phi), np.cos(theta)], axis=-1)
    values = rng.lognormal(-1.0, 1.0, size=(n, channels))
    return MeasurementTable.from_arrays(
        w[:, 0], w[:, 1], values,
        sigma=0.05 * values if sigma else None,
        weight=rng.uniform(0.5, 2.0, n) if weight else None)


def _write_variant(path, table, form, units, quantity, directive_units=True):
    """Write ``table`` by hand (independent of ``to_csv``) in one of the schema's forms."""
    lines = ["# written by the test", f"# quantity: {quantity}"]
    cols, data = [], []
    if form == "vectors":
        cols += ["wi_x", "wi_y", "wi_z", "wo_x", "wo_y", "wo_z"]
        data += [table.wi, table.wo]
    else:
        if directive_units:
            lines.append(f"# units: {units}")
        cols += ["theta_i", "phi_i", "theta_o", "phi_o"]
        for w in (table.wi, table.wo):
            theta = np.arccos(w[:, 2])
            phi = np.mod(np.arctan2(w[:, 1], w[:, 0]), 2 * np.pi)  # [0, 2 pi)
            if units == "deg":
                theta, phi = np.degrees(theta), np.degrees(phi)
            data += [theta[:, None], phi[:, None]]
    factor = table.cos_i[:, None] if quantity == "brdf_cos" else 1.0
    mono = table.channels == ("value",)
    cols += ["value"] if mono else ["r", "g", "b"]
    data.append(table.values * factor)
    if table.sigma is not None:
        cols += ["sigma"] if mono else ["sigma_r", "sigma_g", "sigma_b"]
        data.append(table.sigma * factor)
    if table.weight is not None:
        cols.append("weight")
        data.append(table.weight[:, None])
    lines.append(" , ".join(cols))  # spaces around names are allowed
    rows = np.concatenate(data, axis=1)
    lines += [",".join(repr(float(x)) for x in row) for row in rows]
    Path(path).write_text("\r\n".join(lines) + "\r\n" if form == "angles" else
                          "\n".join(lines) + "\n")


VARIANTS = [
    ("vectors", "deg", "brdf", True),
    ("vectors", "deg", "brdf_cos", True),
    ("angles", "deg", "brdf", True),
    ("angles", "deg", "brdf", False),  # degrees implied
    ("angles", "rad", "brdf", True),
    ("angles", "deg", "brdf_cos", True),
    ("angles", "rad", "brdf_cos", True),
]


@pytest.mark.parametrize("channels,sigma,weight", [(3, False, False), (3, True, False),
                                                   (1, True, False), (1, False, True)])
def test_every_form_parses_to_the_same_table(tmp_path, channels, sigma, weight):
    truth = _random_table(channels=channels, sigma=sigma, weight=weight)
    for form, units, quantity, declared in VARIANTS:
        path = tmp_path / f"{form}-{units}-{quantity}-{declared}.csv"
        _write_variant(path, truth, form, units, quantity, declared)
        t = MeasurementTable.read_csv(path)
        where = path.name
        assert t.channels == truth.channels, where
        assert t.n_samples == truth.n_samples and t.n_dropped == 0, where
        np.testing.assert_allclose(t.wi, truth.wi, rtol=0, atol=1e-13, err_msg=where)
        np.testing.assert_allclose(t.wo, truth.wo, rtol=0, atol=1e-13, err_msg=where)
        np.testing.assert_allclose(t.values, truth.values, rtol=1e-13, err_msg=where)
        assert (t.sigma is None) == (truth.sigma is None)
        if sigma:
            np.testing.assert_allclose(t.sigma, truth.sigma, rtol=1e-13, err_msg=where)
        if weight:
            np.testing.assert_array_equal(t.weight, truth.weight)
        assert t.path == str(path)
        assert t.wi.dtype == np.float64 and t.values.shape == (truth.n_samples, channels)
        if form == "vectors" and quantity == "brdf":  # the numbers are read back exactly
            assert np.array_equal(t.wi, truth.wi) and np.array_equal(t.values, truth.values)


def test_sha256_is_of_the_file_bytes(tmp_path):
    import hashlib

    path = tmp_path / "t.csv"
    _random_table().to_csv(path)
    t = MeasurementTable.read_csv(path)
    assert t.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()


def test_mono_sigma_broadcasts_over_rgb(tmp_path):
    path = tmp_path / "s.csv"
    path.write_text("theta_i,phi_i,theta_o,phi_o,r,g,b,sigma\n10,0,20,180,0.1,0.2,0.3,0.01\n"
                    "30,90,40,270,0.1,0.2,0.3,0.02\n")
    t = MeasurementTable.read_csv(path)
    np.testing.assert_array_equal(t.sigma, [[0.01] * 3, [0.02] * 3])


def test_units_argument_overrides_the_heuristic(tmp_path):
    path = CORPUS / "radians_implied_degrees.csv"
    t = MeasurementTable.read_csv(path, units="rad")
    np.testing.assert_allclose(t.cos_i, np.cos([0.17, 0.52]))
    t = MeasurementTable.read_csv(path, units="deg")  # tiny angles in degrees: asserted
    np.testing.assert_allclose(t.cos_i, np.cos(np.radians([0.17, 0.52])))
    with pytest.raises(MeasurementError, match="declares '# units: deg' but units='rad'"):
        MeasurementTable.read_csv(CORPUS / "radians_declared_degrees.csv", units="rad")


def test_in_plane_and_normal_incidence_degrees_are_not_taken_for_radians(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("theta_i,phi_i,theta_o,phi_o,value\n0,0,0,0,1.0\n0,0,1,180,0.9\n")
    assert MeasurementTable.read_csv(path).n_samples == 2
    path.write_text("theta_i,phi_i,theta_o,phi_o,value\n0,0,0,0,1.0\n")
    assert MeasurementTable.read_csv(path).n_samples == 1


# --------------------------------------------------------------------- drop_invalid


def test_drop_invalid_counts_and_warns(tmp_path):
    path = tmp_path / "mixed.csv"
    path.write_text(
        "# units: deg\n"
        "theta_i,phi_i,theta_o,phi_o,r,g,b\n"
        "10,0,20,180,0.1,0.2,0.3\n"     # 3 ok
        "10,0,20,180,nan,0.2,0.3\n"     # 4 NaN
        "30,0,95,180,0.1,0.2,0.3\n"     # 5 below the horizon
        "# comment\n"
        "30,0,40,180,0.1,-0.2,0.3\n"    # 7 negative
        "-5,0,40,180,0.1,0.2,0.3\n"     # 8 negative theta
        "50,90,60,10,0.5,0.5,0.5\n"     # 9 ok
        "50,90,60,10,inf,-1,0.5\n"      # 10 two problems, one row
    )
    with pytest.warns(MeasurementWarning, match=r"dropped 5 of 7 rows .*line 4, column 'r'"):
        t = MeasurementTable.read_csv(path, drop_invalid=True)
    assert t.n_dropped == 5 and t.n_samples == 2
    np.testing.assert_array_equal(t.values, [[0.1, 0.2, 0.3], [0.5, 0.5, 0.5]])
    with pytest.raises(MeasurementError, match="line 4, column 'r': not a finite number"):
        MeasurementTable.read_csv(path)


def test_drop_invalid_vectors_and_sigma(tmp_path):
    path = tmp_path / "v.csv"
    path.write_text(
        "wi_x,wi_y,wi_z,wo_x,wo_y,wo_z,value,sigma\n"
        "0,0,1,0.6,0,0.8,0.1,0.01\n"
        "0,0,1,0.6,0,-0.8,0.1,0.01\n"   # below
        "0,0,1,0.6,0,0.9,0.1,0.01\n"    # not unit
        "0,0,1,0.6,0,0.8,0.1,0\n"       # sigma 0
        "0,0,1.0005,0.6,0,0.8,0.1,0.01\n"  # within tolerance: kept, renormalised
    )
    with pytest.warns(MeasurementWarning, match="dropped 3 of 5"):
        t = MeasurementTable.read_csv(path, drop_invalid=True)
    assert t.n_dropped == 3 and t.n_samples == 2
    np.testing.assert_array_equal(t.wi, [[0, 0, 1], [0, 0, 1]])


def test_drop_invalid_with_nothing_left_raises(tmp_path):
    path = tmp_path / "all_bad.csv"
    path.write_text("theta_i,phi_i,theta_o,phi_o,value\n10,0,20,0,-1\n10,0,20,0,nan\n")
    with pytest.raises(MeasurementError, match="no valid rows: all 2 rows are invalid"):
        MeasurementTable.read_csv(path, drop_invalid=True)


def test_clean_file_with_drop_invalid_does_not_warn(tmp_path):
    path = tmp_path / "ok.csv"
    _random_table().to_csv(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t = MeasurementTable.read_csv(path, drop_invalid=True)
    assert t.n_dropped == 0


# --------------------------------------------------------------------- from_arrays


def test_from_arrays_shapes_defaults_and_copies():
    wi = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    wo = np.array([[0.0, 0.6, 0.8], [0.0, 0.0, 1.0005]])
    values = np.array([0.5, 0.25])
    t = MeasurementTable.from_arrays(wi, wo, values, sigma=0.1)
    assert t.values.shape == (2, 1) and t.channels == ("value",)
    np.testing.assert_array_equal(t.sigma, [[0.1], [0.1]])
    np.testing.assert_allclose(np.linalg.norm(t.wo, axis=1), 1.0, rtol=0, atol=1e-15)
    assert wo[1, 2] == 1.0005  # the input is not modified
    assert not t.values.flags.writeable and not t.wi.flags.writeable
    with pytest.raises(ValueError):
        t.values[0, 0] = 1.0
    t3 = MeasurementTable.from_arrays(wi, wo, np.ones((2, 3)), weight=[1, 2])
    assert t3.channels == ("r", "g", "b") and t3.weight.shape == (2,)
    t5 = MeasurementTable.from_arrays(wi, wo, np.ones((2, 5)))
    assert t5.channels == ("c0", "c1", "c2", "c3", "c4")
    np.testing.assert_array_equal(t3.cos_i, [1.0, 0.8])


GOOD_WI = [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]]
GOOD_WO = [[0.0, 0.6, 0.8], [0.0, 0.0, 1.0]]


@pytest.mark.parametrize("kwargs,fragment", [
    (dict(wi=[[0, 0, 1]]), "wi must have shape (2, 3)"),
    (dict(wo=np.zeros((2, 2))), "wo must have shape (2, 3)"),
    (dict(values=np.ones((2, 3, 1))), "values must have shape (N,) or (N, C)"),
    (dict(values=[]), "values must have shape"),
    (dict(values=["a", "b"]), "values is not a numeric array"),
    (dict(values=[1.0, np.nan]), "row 1, column 'values': not finite"),
    (dict(wi=[[0, 0, 1], [np.inf, 0, 0.8]]), "row 1, column 'wi': not finite"),
    (dict(wo=[[0, 0, 1], [0.6, 0, -0.8]]), "row 1, column 'wo': direction at or below the horizon"),
    (dict(wi=[[0, 0, 0], [0.6, 0, 0.8]]), "row 0, column 'wi': direction at or below the horizon"),
    (dict(wi=[[0, 0, 1], [0.6, 0, 0.9]]), "row 1, column 'wi': not a unit vector"),
    (dict(values=[1.0, -0.5]), "row 1, column 'values': negative BRDF value"),
    (dict(sigma=[0.1, 0.0]), "row 1, column 'sigma': sigma must be > 0"),
    (dict(sigma=np.ones((3, 1))), "does not broadcast"),
    (dict(weight=[1.0, -1.0]), "row 1, column 'weight': weight must be >= 0"),
    (dict(weight=[0.0, 0.0]), "all weights are zero"),
    (dict(weight=[1.0]), "weight must have shape (2,)"),
    (dict(sigma=0.1, weight=[1.0, 1.0]), "give sigma or weight, not both"),
    (dict(channels=("r", "g")), "channels must be 1 strings"),
])
def test_from_arrays_rejects(kwargs, fragment):
    args = dict(wi=GOOD_WI, wo=GOOD_WO, values=[1.0, 2.0])
    args.update(kwargs)
    with pytest.raises(MeasurementError) as info:
        MeasurementTable.from_arrays(**args)
    assert str(info.value).startswith("from_arrays")
    assert fragment in str(info.value), str(info.value)


def test_direct_construction_checks_shapes():
    with pytest.raises(ValueError, match="wo must have shape"):
        MeasurementTable(wi=np.zeros((2, 3)), wo=np.zeros((3, 3)), values=np.zeros((2, 1)),
                         channels=("value",))
    with pytest.raises(ValueError, match="channel names"):
        MeasurementTable(wi=np.zeros((2, 3)), wo=np.zeros((2, 3)), values=np.zeros((2, 1)))


# --------------------------------------------------------------------- derived tables


def test_select_and_subsample():
    t = _random_table(n=100, sigma=True)
    mask = t.cos_i > 0.5
    s = t.select(mask)
    assert s.n_samples == mask.sum()
    np.testing.assert_array_equal(s.sigma, t.sigma[mask])
    np.testing.assert_array_equal(t.select(np.array([3, 1])).values, t.values[[3, 1]])
    a, b = t.subsample(10, seed=3), t.subsample(10, seed=3)
    assert a.n_samples == 10 and np.array_equal(a.wi, b.wi)
    assert not np.array_equal(a.wi, t.subsample(10, seed=4).wi)
    idx = [np.flatnonzero((t.wi == row).all(axis=1))[0] for row in a.wi]
    assert idx == sorted(idx)  # original order kept
    assert t.subsample(1000) is t
    for bad in (np.ones(3, bool), np.zeros(100, bool), np.array([0.5]), np.array([100])):
        with pytest.raises(ValueError):
            t.select(bad)
    with pytest.raises(ValueError):
        t.subsample(0)


def test_to_csv_round_trip_and_atomic(tmp_path):
    t = _random_table(sigma=True)
    path = tmp_path / "out.csv"
    t.to_csv(path, comments=["made by a test"])
    text = path.read_text()
    assert text.startswith("# made by a test\n# quantity: brdf\nwi_x,")
    back = MeasurementTable.read_csv(path)
    for name in ("wi", "wo", "values", "sigma"):
        assert np.array_equal(getattr(back, name), getattr(t, name)), name
    with pytest.raises(FileExistsError):
        t.to_csv(path)
    for directions in ("angles",):
        for units in ("deg", "rad"):
            for quantity in ("brdf", "brdf_cos"):
                t.to_csv(path, directions=directions, units=units, quantity=quantity,
                         force=True)
                back = MeasurementTable.read_csv(path)
                np.testing.assert_allclose(back.wi, t.wi, rtol=0, atol=1e-14)
                np.testing.assert_allclose(back.values, t.values, rtol=1e-14)
                np.testing.assert_allclose(back.sigma, t.sigma, rtol=1e-14)
    assert sorted(os.listdir(tmp_path)) == ["out.csv"]  # no temp file left behind
    w = _random_table(channels=1, weight=True)
    w.to_csv(path, force=True)
    assert np.array_equal(MeasurementTable.read_csv(path).weight, w.weight)


def test_to_csv_failure_leaves_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "out.csv"
    path.write_text("old")
    t = _random_table()

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savetxt", boom)
    with pytest.raises(RuntimeError):
        t.to_csv(path, force=True)
    assert path.read_text() == "old" and sorted(os.listdir(tmp_path)) == ["out.csv"]


def test_to_csv_rejects_unknown_channels(tmp_path):
    t = _random_table(channels=2)
    with pytest.raises(ValueError, match="channels r, g, b or value"):
        t.to_csv(tmp_path / "x.csv")


def test_large_file_parses(tmp_path):
    """10^5 rows through the fast path, with a bad row at the end found on the slow path."""
    n = 100_000
    t = _random_table(n=n)
    path = tmp_path / "big.csv"
    t.to_csv(path)
    back = MeasurementTable.read_csv(path)
    assert back.n_samples == n and np.array_equal(back.values, t.values)
    with open(path, "a") as f:
        f.write("0,0,1,0,0,1,0.1,x,0.1\n")
    with pytest.raises(MeasurementError, match=rf"line {n + 3}, column 'g': not a number"):
        MeasurementTable.read_csv(path)


def test_to_csv_file_mode_is_that_of_a_plain_open(tmp_path):
    umask = os.umask(0o022)
    try:
        path = tmp_path / "m.csv"
        _random_table().to_csv(path)
        assert path.stat().st_mode & 0o777 == 0o644
        path.chmod(0o640)  # an existing file keeps its mode
        _random_table().to_csv(path, force=True)
        assert path.stat().st_mode & 0o777 == 0o640
    finally:
        os.umask(umask)


# ------------------------------------------------------------- hostile input ([trust] 6, 9, 10)

_GOOD_ROW = "10,0,20,180,0.1,0.2,0.3\n"


@pytest.mark.parametrize("cell", ["３０", "٣٠", "1_0", "١٠.٥"])
def test_non_ascii_digits_are_not_numbers(tmp_path, cell):
    path = tmp_path / "digits.csv"
    path.write_text(f"theta_i,phi_i,theta_o,phi_o,r,g,b\n{_GOOD_ROW}{cell},0,20,180,0.1,0.2,0.3\n",
                    encoding="utf-8")
    with pytest.raises(MeasurementError, match=r"line 3, column 'theta_i': not a number") as e:
        MeasurementTable.read_csv(path)
    assert e.value.value == cell


@pytest.mark.parametrize("name", ["r\x1b[31m", "g\x07", "x\x00y", "b\u202e"])
def test_header_names_in_messages_are_escaped(tmp_path, name):
    path = tmp_path / "esc.csv"
    path.write_text(f"theta_i,phi_i,theta_o,phi_o,{name}\n{_GOOD_ROW}", encoding="utf-8")
    with pytest.raises(MeasurementError) as e:
        MeasurementTable.read_csv(path)
    message = str(e.value)
    assert message.isprintable(), repr(message)
    assert "unknown column" in message


def test_control_characters_in_the_file_name_are_escaped(tmp_path):
    path = tmp_path / "bad\x1bname.csv"
    path.write_text("theta_i,phi_i,theta_o,phi_o,r,g,b\n10,0,20,180,-1,0.2,0.3\n")
    with pytest.raises(MeasurementError, match="negative BRDF value") as e:
        MeasurementTable.read_csv(path)
    assert "bad\\x1bname.csv" in str(e.value) and str(e.value).isprintable()


@pytest.mark.parametrize("reader", ["read_csv", "read_merl"])
def test_special_files_are_refused_before_any_read(tmp_path, reader):
    """/dev/zero would be read until memory runs out, a FIFO would block: one line each."""
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    for path, kind in ((fifo, r"a FIFO \(named pipe\)"), ("/dev/zero", "a character device")):
        with pytest.raises(OSError, match=f"is {kind}, not a regular file") as e:
            getattr(MeasurementTable, reader)(path)
        assert "\n" not in str(e.value)
    with pytest.raises(IsADirectoryError, match="is a directory"):
        getattr(MeasurementTable, reader)(tmp_path)


def test_symlinked_input_is_read(tmp_path):
    target = tmp_path / "real.csv"
    target.write_text(f"theta_i,phi_i,theta_o,phi_o,r,g,b\n{_GOOD_ROW}")
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    assert MeasurementTable.read_csv(link).n_samples == 1
