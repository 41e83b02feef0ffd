"""Evaluation decalibration CSV files: format, errors, sampling.

References: literal CSV text in the original format (values typed by hand),
exact float equality for write -> read round trips, scipy's Kolmogorov-Smirnov
test against the uniform distribution for the sampler.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from lccnet_jax.data import decal_csv

ORIGINAL_TEXT = """id,tx,ty,tz,rx,ry,rz
0,0.1234,-1.4999,0.0001,0.3490,-0.1000,0.0000
1,-0.5000,0.2500,1.2000,-0.3490,0.0500,0.2000
2,1.0000,0.0000,-0.7500,0.0010,-0.0020,-0.3000
"""
ORIGINAL_PARAMS = np.array(
    [
        [0.1234, -1.4999, 0.0001, 0.3490, -0.1000, 0.0000],
        [-0.5000, 0.2500, 1.2000, -0.3490, 0.0500, 0.2000],
        [1.0000, 0.0000, -0.7500, 0.0010, -0.0020, -0.3000],
    ]
)


def test_filename_matches_the_original_pattern():
    assert (
        decal_csv.decalibration_filename(max_rotation_deg=20, max_translation_m=1.5)
        == "val_RT_left_seq00_20.00_1.50.csv"
    )
    assert (
        decal_csv.decalibration_filename(max_rotation_deg=1, max_translation_m=0.1) == "val_RT_left_seq00_1.00_0.10.csv"
    )


def test_reads_a_file_in_the_original_format(tmp_path):
    path = tmp_path / "val_RT_left_seq00_20.00_1.50.csv"
    path.write_text(ORIGINAL_TEXT)
    ids, params = decal_csv.read_decalibrations(path)
    np.testing.assert_array_equal(ids, [0, 1, 2])
    assert ids.dtype == np.int64 and params.dtype == np.float64
    np.testing.assert_array_equal(params, ORIGINAL_PARAMS)


def test_crlf_blank_lines_and_spaces_are_accepted(tmp_path):
    path = tmp_path / "d.csv"
    path.write_bytes(b"id, tx, ty, tz, rx, ry, rz\r\n\r\n 5 ,1,2,3,0.1,0.2,0.3\r\n")
    ids, params = decal_csv.read_decalibrations(path)
    np.testing.assert_array_equal(ids, [5])
    np.testing.assert_array_equal(params, [[1, 2, 3, 0.1, 0.2, 0.3]])


def test_write_read_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(3)
    params = rng.normal(size=(50, 6)) * np.array([1, 1, 1, 1e-3, 1e-7, 3])
    path = tmp_path / "sub" / "rt.csv"
    decal_csv.write_decalibrations(path, params, ids=np.arange(50)[::-1].copy())
    ids, back = decal_csv.read_decalibrations(path)
    np.testing.assert_array_equal(ids, np.arange(50)[::-1])
    np.testing.assert_array_equal(back, params)
    assert path.read_text().splitlines()[0] == "id,tx,ty,tz,rx,ry,rz"


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "is empty"),
        ("id,tx,ty,tz,rx,ry,rz\n", "no data row"),
        ("id,x,y,z,rx,ry,rz\n0,1,2,3,4,5,6\n", "line 1: header"),
        ("id,tx,ty,tz,rx,ry,rz\n0,1,2,3,4,5,6\n1,1,2,3,4,5\n", "line 3: expected 7"),
        ("id,tx,ty,tz,rx,ry,rz\n0,1,2,3,4,5,6,7\n", "line 2: expected 7"),
        ("id,tx,ty,tz,rx,ry,rz\n0,1,abc,3,4,5,6\n", "line 2: column ty value 'abc'"),
        ("id,tx,ty,tz,rx,ry,rz\n0,1,2,3,4,5,6\n\n1,1,2,nan,4,5,6\n", "line 4: column tz value 'nan' is not finite"),
        ("id,tx,ty,tz,rx,ry,rz\n0,1,2,3,inf,5,6\n", "line 2: column rx value 'inf'"),
        ("id,tx,ty,tz,rx,ry,rz\n0.5,1,2,3,4,5,6\n", "line 2: id '0.5'"),
        ("id,tx,ty,tz,rx,ry,rz\nx,1,2,3,4,5,6\n", "line 2: id 'x'"),
        ("id,tx,ty,tz,rx,ry,rz\n0,1,2,3,4,5,6\n0,1,2,3,4,5,6\n", "line 3: id 0 already appears on line 2"),
    ],
)
def test_bad_files_name_file_and_line(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError) as err:
        decal_csv.read_decalibrations(path)
    assert str(path) in str(err.value)
    assert message in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.csv"):
        decal_csv.read_decalibrations(tmp_path / "nope.csv")


def test_write_rejects_bad_arrays(tmp_path):
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        decal_csv.write_decalibrations(tmp_path / "a.csv", np.zeros((3, 5)))
    with pytest.raises(ValueError, match="NaN"):
        decal_csv.write_decalibrations(tmp_path / "a.csv", np.full((1, 6), np.nan))
    with pytest.raises(ValueError, match="unique"):
        decal_csv.write_decalibrations(tmp_path / "a.csv", np.zeros((2, 6)), ids=np.array([1, 1]))


def test_generate_is_per_axis_uniform_and_seeded():
    n = 20000
    params = decal_csv.generate_decalibrations(n, max_translation_m=1.5, max_rotation_deg=20.0, seed=7)
    assert params.shape == (n, 6)
    max_r = math.radians(20.0)
    for axis in range(6):
        bound = 1.5 if axis < 3 else max_r
        column = params[:, axis]
        assert np.abs(column).max() <= bound
        # KS against U(-bound, bound): fails for a clipped, shifted or Gaussian axis.
        assert stats.kstest(column, stats.uniform(loc=-bound, scale=2 * bound).cdf).pvalue > 1e-3, axis
    # the six axes are independent of each other
    assert np.abs(np.corrcoef(params.T) - np.eye(6)).max() < 0.05
    again = decal_csv.generate_decalibrations(n, max_translation_m=1.5, max_rotation_deg=20.0, seed=7)
    np.testing.assert_array_equal(params, again)
    other = decal_csv.generate_decalibrations(n, max_translation_m=1.5, max_rotation_deg=20.0, seed=8)
    assert not np.allclose(params, other)


def test_generate_rejects_bad_arguments():
    with pytest.raises(ValueError, match="n must"):
        decal_csv.generate_decalibrations(0, max_translation_m=1.0, max_rotation_deg=1.0, seed=0)
    with pytest.raises(ValueError, match="max_rotation_deg"):
        decal_csv.generate_decalibrations(3, max_translation_m=1.0, max_rotation_deg=-1.0, seed=0)


def test_load_or_create(tmp_path):
    path = tmp_path / decal_csv.decalibration_filename(max_rotation_deg=10, max_translation_m=1.0)
    created = decal_csv.load_or_create_decalibrations(path, 30, max_translation_m=1.0, max_rotation_deg=10.0, seed=1)
    assert path.is_file() and created.shape == (30, 6)
    np.testing.assert_array_equal(
        created, decal_csv.generate_decalibrations(30, max_translation_m=1.0, max_rotation_deg=10.0, seed=1)
    )
    # second call reads the file (another seed must not matter)
    again = decal_csv.load_or_create_decalibrations(path, 30, max_translation_m=1.0, max_rotation_deg=10.0, seed=99)
    np.testing.assert_array_equal(again, created)
    with pytest.raises(ValueError, match="expected ids 0..28 for a split of 29"):
        decal_csv.load_or_create_decalibrations(path, 29, max_translation_m=1.0, max_rotation_deg=10.0)
    with pytest.raises(ValueError, match="exceed the requested range"):
        decal_csv.load_or_create_decalibrations(path, 30, max_translation_m=0.1, max_rotation_deg=10.0)


def test_load_with_extra_rows(tmp_path):
    # eval.py on the first n frames of a sequence whose file covers all of it
    path = tmp_path / "val.csv"
    full = decal_csv.generate_decalibrations(5, max_translation_m=1.5, max_rotation_deg=20.0, seed=3)
    decal_csv.write_decalibrations(path, full[::-1], ids=np.arange(5)[::-1])
    kw = dict(max_translation_m=1.5, max_rotation_deg=20.0, allow_extra_rows=True)
    np.testing.assert_array_equal(decal_csv.load_or_create_decalibrations(path, 3, **kw), full[:3])
    np.testing.assert_array_equal(decal_csv.load_or_create_decalibrations(path, 5, **kw), full)
    with pytest.raises(ValueError, match="expected ids 0..2"):
        decal_csv.load_or_create_decalibrations(path, 3, max_translation_m=1.5, max_rotation_deg=20.0)
    decal_csv.write_decalibrations(path, full[:2], ids=np.array([0, 2]))
    with pytest.raises(ValueError, match=r"no row for ids \[1\]"):
        decal_csv.load_or_create_decalibrations(path, 3, **kw)
    # the range check applies to the rows that are used
    decal_csv.write_decalibrations(path, np.concatenate([full[:3] * 0.1, full[3:]]), ids=np.arange(5))
    assert decal_csv.load_or_create_decalibrations(path, 3, max_translation_m=0.15, max_rotation_deg=2.0,
                                                   allow_extra_rows=True).shape == (3, 6)


def test_load_orders_rows_by_id(tmp_path):
    path = tmp_path / "perm.csv"
    path.write_text("id,tx,ty,tz,rx,ry,rz\n2,0.3,0,0,0,0,0\n0,0.1,0,0,0,0,0\n1,0.2,0,0,0,0,0\n")
    params = decal_csv.load_or_create_decalibrations(path, 3, max_translation_m=1.0, max_rotation_deg=1.0)
    np.testing.assert_array_equal(params[:, 0], [0.1, 0.2, 0.3])


def test_four_decimal_files_at_the_range_edge_are_accepted(tmp_path):
    # 20 deg = 0.349066 rad, written with 4 decimals by the original code as 0.3491.
    path = tmp_path / "edge.csv"
    path.write_text("id,tx,ty,tz,rx,ry,rz\n0,1.5,-1.5,0,0.3491,-0.3491,0\n")
    params = decal_csv.load_or_create_decalibrations(path, 1, max_translation_m=1.5, max_rotation_deg=20.0)
    np.testing.assert_array_equal(params, [[1.5, -1.5, 0, 0.3491, -0.3491, 0]])


def test_a_write_that_fails_leaves_the_previous_file(tmp_path, monkeypatch):
    """The files the project rewrites (decalibration CSVs, rig.json, config.json, reports) are replaced in one
    step: when the rename never happens (a kill before it), the old file is there, whole."""
    import os

    from lccnet_jax.interruption import write_text_atomic

    path = tmp_path / "d.csv"
    decal_csv.write_decalibrations(path, np.zeros((2, 6)))
    before = path.read_text()

    def killed(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        decal_csv.write_decalibrations(path, np.ones((5, 6)))
    with pytest.raises(KeyboardInterrupt):
        write_text_atomic(path, "x")
    assert path.read_text() == before
    monkeypatch.undo()
    assert write_text_atomic(tmp_path / "new" / "a.txt", "é\n").read_text(encoding="utf-8") == "é\n"
