"""Fixed evaluation decalibrations in the original LCCNet CSV format.

Host code: numpy and CSV files.

Evaluation starts every test frame from one fixed miscalibration, stored as a
CSV file (docs/REFERENCE.md, "Decalibration sampling"):

- file name ``val_RT_left_seq00_{max_r:.2f}_{max_t:.2f}.csv`` (degrees, metres;
  :func:`decalibration_filename`);
- header ``id,tx,ty,tz,rx,ry,rz``; one row per frame: the frame's id (the
  record index of the evaluation split), then the parameters of the sampled
  ``H_init = T(t) @ Rz(rz) @ Ry(ry) @ Rx(rx)`` (translation in metres, Euler
  angles in radians). These are the parameters of ``H_init``, not of the
  applied ``G = inv(H_init)``; :func:`lccnet_jax.geometry.decalibration_from_params`
  turns a row into ``G``.

Files users bring from the original code are read as they are; files written
here use the same header and ``repr``-exact floats, so a write -> read round
trip is lossless.

:func:`generate_decalibrations` draws each of the six parameters independently
and uniformly, ``t ~ U(-max_t, max_t)`` m and ``r ~ U(-max_r, max_r)`` degrees
(stored in radians), the training distribution of the same section, which
gives no other rule for the test files (no clipping of ``tz``), so none is
applied here.
"""

from __future__ import annotations

import math
import os
import pathlib

import numpy as np

from lccnet_jax.errors import DataError
from lccnet_jax.interruption import write_text_atomic

PathLike = str | os.PathLike

HEADER = ("id", "tx", "ty", "tz", "rx", "ry", "rz")


def decalibration_filename(*, max_rotation_deg: float, max_translation_m: float, sequence: str = "00") -> str:
    """The original file name, e.g. ``val_RT_left_seq00_20.00_1.50.csv``."""
    return f"val_RT_left_seq{sequence}_{max_rotation_deg:.2f}_{max_translation_m:.2f}.csv"


def read_decalibrations(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Reads a decalibration CSV file.

    Blank lines are ignored; whitespace around fields is stripped.

    Args:
      path: the CSV file.

    Returns:
      ``ids`` ``(N,)`` int64 in file order and ``params`` ``(N, 6)`` float64
      ``[tx, ty, tz, rx, ry, rz]`` (metres, radians) of ``H_init``.

    Raises:
      FileNotFoundError: ``path`` does not exist.
      DataError: the file is empty or has no data row, the header is not
        ``id,tx,ty,tz,rx,ry,rz``, or a row (named by file and line) has the
        wrong number of columns, a non-integer id, a repeated id, a non-numeric
        value or a NaN / infinite value.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"decalibration file not found: {path}")
    ids: list[int] = []
    rows: list[list[float]] = []
    seen: dict[int, int] = {}
    header_seen = False
    with open(path, encoding="utf-8-sig", newline="") as f:
        for line_no, line in enumerate(f, start=1):
            if not line.strip():
                continue
            fields = [v.strip() for v in line.rstrip("\r\n").split(",")]
            if not header_seen:
                if tuple(fields) != HEADER:
                    raise DataError(
                        f"decalibration file {path}, line {line_no}: header must be {','.join(HEADER)!r}, "
                        f"got {line.strip()[:80]!r}"
                    )
                header_seen = True
                continue
            where = f"decalibration file {path}, line {line_no}"
            if len(fields) != len(HEADER):
                raise DataError(f"{where}: expected {len(HEADER)} comma-separated columns, got {len(fields)}")
            try:
                id_float = float(fields[0])
            except ValueError:
                raise DataError(f"{where}: id {fields[0]!r} is not a number") from None
            if not (math.isfinite(id_float) and id_float == int(id_float) and id_float >= 0):
                raise DataError(f"{where}: id {fields[0]!r} is not a non-negative integer")
            frame_id = int(id_float)
            if frame_id in seen:
                raise DataError(f"{where}: id {frame_id} already appears on line {seen[frame_id]}")
            seen[frame_id] = line_no
            values = []
            for name, text in zip(HEADER[1:], fields[1:]):
                try:
                    value = float(text)
                except ValueError:
                    raise DataError(f"{where}: column {name} value {text!r} is not a number") from None
                if not math.isfinite(value):
                    raise DataError(f"{where}: column {name} value {text!r} is not finite")
                values.append(value)
            ids.append(frame_id)
            rows.append(values)
    if not header_seen:
        raise DataError(f"decalibration file {path} is empty (expected header {','.join(HEADER)!r})")
    if not rows:
        raise DataError(f"decalibration file {path} has a header but no data row")
    return np.asarray(ids, dtype=np.int64), np.asarray(rows, dtype=np.float64).reshape(-1, 6)


def write_decalibrations(path: PathLike, params: np.ndarray, *, ids: np.ndarray | None = None) -> None:
    """Writes a decalibration CSV file (parent folders are created).

    Args:
      path: the CSV file (overwritten).
      params: ``(N, 6)`` ``[tx, ty, tz, rx, ry, rz]`` (metres, radians) of ``H_init``.
      ids: ``(N,)`` non-negative unique integer ids; default ``0 .. N-1``.

    Raises:
      DataError: ``params`` is not ``(N, 6)`` with N >= 1 or not finite, or the
        ids do not match.
    """
    params = np.asarray(params, dtype=np.float64)
    if params.ndim != 2 or params.shape[1] != 6 or params.shape[0] == 0:
        raise DataError(f"params must have shape (N, 6) with N >= 1, got {params.shape}")
    if not np.all(np.isfinite(params)):
        raise DataError("params contain NaN or infinite values")
    if ids is None:
        ids = np.arange(params.shape[0], dtype=np.int64)
    ids = np.asarray(ids)
    if ids.shape != (params.shape[0],):
        raise DataError(f"ids must have shape ({params.shape[0]},), got {ids.shape}")
    if not np.issubdtype(ids.dtype, np.integer) or (ids < 0).any() or len(np.unique(ids)) != len(ids):
        raise DataError("ids must be unique non-negative integers")
    lines = [",".join(HEADER)]
    lines += [f"{int(i)}," + ",".join(repr(float(v)) for v in row) for i, row in zip(ids, params)]
    write_text_atomic(path, "\n".join(lines) + "\n")


def _check_ranges(*, max_translation_m: float, max_rotation_deg: float) -> None:
    if not (math.isfinite(max_translation_m) and max_translation_m >= 0):
        raise DataError(f"max_translation_m must be finite and >= 0, got {max_translation_m}")
    if not (math.isfinite(max_rotation_deg) and 0 <= max_rotation_deg <= 180):
        raise DataError(f"max_rotation_deg must be in [0, 180], got {max_rotation_deg}")


def generate_decalibrations(n: int, *, max_translation_m: float, max_rotation_deg: float, seed: int) -> np.ndarray:
    """Draws ``n`` fixed decalibrations, each parameter independently uniform.

    Args:
      n: number of rows (frames), >= 1.
      max_translation_m: ``tx, ty, tz ~ U(-max_translation_m, max_translation_m)`` metres.
      max_rotation_deg: ``rx, ry, rz ~ U(-max_rotation_deg, max_rotation_deg)``
        degrees, returned in radians.
      seed: seed of ``numpy.random.default_rng``.

    Returns:
      ``(n, 6)`` float64 ``[tx, ty, tz, rx, ry, rz]`` of ``H_init``.
    """
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise DataError(f"n must be an int >= 1, got {n!r}")
    _check_ranges(max_translation_m=max_translation_m, max_rotation_deg=max_rotation_deg)
    rng = np.random.default_rng(seed)
    max_r = math.radians(max_rotation_deg)
    high = np.array([max_translation_m] * 3 + [max_r] * 3)
    return rng.uniform(-high, high, size=(int(n), 6))


def load_or_create_decalibrations(
    path: PathLike, n: int, *, max_translation_m: float, max_rotation_deg: float, seed: int = 0,
    allow_extra_rows: bool = False,
) -> np.ndarray:
    """The decalibration of every record of an evaluation split, from ``path``.

    If ``path`` exists it is read (as brought from the original code or written
    earlier); otherwise :func:`generate_decalibrations` draws ``n`` rows with
    ``seed`` and they are written to ``path`` first.

    Args:
      path: the CSV file.
      n: number of records of the split; the file's ids must be exactly
        ``0 .. n-1`` (any order).
      max_translation_m: range of the translations, metres.
      max_rotation_deg: range of the rotations, degrees.
      seed: seed used when the file is created.
      allow_extra_rows: the file may also hold ids ``>= n`` (ignored), e.g. a
        full sequence's file when only its first ``n`` frames are evaluated;
        every id ``0 .. n-1`` must still be there.

    Returns:
      ``(n, 6)`` float64; row ``i`` is the ``H_init`` of record ``i``.

    Raises:
      DataError: the file's ids are not ``0 .. n-1`` (or miss one of them
        with ``allow_extra_rows``), or a value lies outside the given ranges
        (the file was made for another range model).
    """
    path = pathlib.Path(path)
    if not path.exists():
        params = generate_decalibrations(
            n, max_translation_m=max_translation_m, max_rotation_deg=max_rotation_deg, seed=seed
        )
        write_decalibrations(path, params)
        return params
    _check_ranges(max_translation_m=max_translation_m, max_rotation_deg=max_rotation_deg)
    ids, params = read_decalibrations(path)
    if allow_extra_rows:
        missing = np.setdiff1d(np.arange(n), ids)
        if missing.size:
            raise DataError(
                f"decalibration file {path} has no row for ids {missing[:10].tolist()}"
                f"{' ...' if missing.size > 10 else ''} ({missing.size} of the {n} records)"
            )
        keep = ids < n
        ids, params = ids[keep], params[keep]
    elif len(ids) != n or ids.min() != 0 or ids.max() != n - 1:
        raise DataError(
            f"decalibration file {path}: has {len(ids)} rows with ids {ids.min()}..{ids.max()}, "
            f"expected ids 0..{n - 1} for a split of {n} records"
        )
    tol = 1e-4  # the original code wrote 4 decimals; rounding may cross the bound by 5e-5
    max_t = np.abs(params[:, :3]).max()
    max_r = np.abs(params[:, 3:]).max()
    if max_t > max_translation_m + tol or max_r > math.radians(max_rotation_deg) + tol:
        raise DataError(
            f"decalibration file {path}: largest |t| {max_t:.4f} m / |r| {math.degrees(max_r):.3f} deg exceed the "
            f"requested range {max_translation_m} m / {max_rotation_deg} deg (a file for another range?)"
        )
    out = np.empty_like(params)
    out[ids] = params
    return out
