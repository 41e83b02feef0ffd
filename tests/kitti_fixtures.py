"""Writers of KITTI-format folders for tests: calib files parsed by hand, raw drives laid out from object frames."""

from __future__ import annotations

import pathlib
import shutil

import numpy as np


def hand_parse(path: pathlib.Path) -> dict[str, np.ndarray]:
    """``key: numbers`` lines of a KITTI calib file (non-numeric lines skipped), parsed without the project's code."""
    out = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            key, rest = line.split(":", 1)
            try:
                out[key] = np.array([float(x) for x in rest.split()])
            except ValueError:
                pass
    return out


def _fmt(values) -> str:
    """KITTI raw files write 7 significant digits (``%e``); check nothing is lost."""
    values = np.asarray(values, np.float64).ravel()
    text = " ".join(f"{v:e}" for v in values)
    assert np.array_equal([float(t) for t in text.split()], values)
    return text


def write_raw_from_object(
    object_split: pathlib.Path, root: pathlib.Path, object_ids: list[int], *, date: str, drive: str
) -> pathlib.Path:
    """Lays out ``<root>/<date>/<drive>/`` in the real raw format from object frames and their calib file.

    The date's calib files are written from the first frame's object calib
    (``P_rect_0k``, ``R_rect_00``, velodyne -> cam0); a second drive of an
    existing date keeps that date's files. Returns the drive folder.
    """
    date_dir = root / date
    if not (date_dir / "calib_cam_to_cam.txt").is_file():
        c = hand_parse(object_split / "calib" / f"{object_ids[0]:06d}.txt")
        date_dir.mkdir(parents=True, exist_ok=True)
        cam_lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
        for cam in range(4):
            cam_lines += [
                f"S_{cam:02d}: {_fmt([1392, 512])}",
                f"K_{cam:02d}: {_fmt([984.2439, 0, 690, 0, 980.8141, 233.1966, 0, 0, 1])}",
                f"D_{cam:02d}: {_fmt([-0.3728755, 0.2037299, 0.002219027, 0.001383707, -0.07233722])}",
                f"R_{cam:02d}: {_fmt(np.eye(3))}",
                f"T_{cam:02d}: {_fmt([0.0, 0.0, 0.0])}",
                f"S_rect_{cam:02d}: {_fmt([1242, 375])}",
                f"R_rect_{cam:02d}: {_fmt(c['R0_rect'] if cam == 0 else np.eye(3))}",
                f"P_rect_{cam:02d}: {_fmt(c[f'P{cam}'])}",
            ]
        (date_dir / "calib_cam_to_cam.txt").write_text("\n".join(cam_lines) + "\n")
        Tr = c["Tr_velo_to_cam"].reshape(3, 4)
        velo_lines = [
            "calib_time: 15-Mar-2012 11:37:16",
            f"R: {_fmt(Tr[:, :3])}",
            f"T: {_fmt(Tr[:, 3])}",
            "delta_f: 0.000000e+00 0.000000e+00",
            "delta_c: 0.000000e+00 0.000000e+00",
        ]
        (date_dir / "calib_velo_to_cam.txt").write_text("\n".join(velo_lines) + "\n")
    drive_dir = date_dir / drive
    (drive_dir / "velodyne_points" / "data").mkdir(parents=True)
    (drive_dir / "image_02" / "data").mkdir(parents=True)
    for k, i in enumerate(object_ids):
        shutil.copy(object_split / "velodyne" / f"{i:06d}.bin", drive_dir / "velodyne_points" / "data" / f"{k:010d}.bin")
        shutil.copy(object_split / "image_2" / f"{i:06d}.png", drive_dir / "image_02" / "data" / f"{k:010d}.png")
    return drive_dir
