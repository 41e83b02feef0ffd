"""A rig's own files for calibration: the calibration file, scans, a KITTI-layout folder.

- calibration file: JSON ``{"K": 3x3, "T_cam_lidar": 4x4}`` (pixels, metres;
  ``T_cam_lidar`` maps LiDAR points into the camera) or a KITTI calib file
  (odometry ``calib.txt`` with ``P2`` and ``Tr``, or an object calib file);
- scans: KITTI ``.bin`` (float32 x, y, z, reflectance) or ``.npy`` ``(N, >=3)``,
  LiDAR frame, metres;
- a KITTI-layout folder: ``image_2/*.png`` and ``velodyne/*.bin``.

Every reader raises :class:`lccnet_jax.errors.DataError` (or
``FileNotFoundError``) naming the file and what is wrong.
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Sequence

import numpy as np

from lccnet_jax.data.kitti import read_velodyne_bin
from lccnet_jax.errors import DataError
from lccnet_jax.geometry import check_extrinsic, check_intrinsics
from lccnet_jax.interruption import write_text_atomic

PathLike = str | os.PathLike


def read_calibration(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``(K (3, 3), T_cam_lidar (4, 4))`` float64 from a JSON or KITTI calib file.

    Raises:
      FileNotFoundError: no such file.
      DataError: missing keys, wrong shapes, a non-rigid extrinsic.
    """
    path = pathlib.Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"calibration file not found: {path}")
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(path.read_text())
        except ValueError as err:
            raise DataError(f"calibration file {path}: not valid JSON ({err})") from None
        missing = [k for k in ("K", "T_cam_lidar") if not isinstance(data, dict) or k not in data]
        if missing:
            raise DataError(f"calibration file {path}: missing keys {missing} (expected {{\"K\": 3x3, \"T_cam_lidar\": 4x4}})")
        try:
            K, T = np.asarray(data["K"], np.float64), np.asarray(data["T_cam_lidar"], np.float64)
        except (TypeError, ValueError):
            raise DataError(f"calibration file {path}: K and T_cam_lidar must be numeric nested lists") from None
    else:
        from lccnet_jax.data.kitti_calib import object_calibration, odometry_calibration, read_calib_file

        keys = read_calib_file(path)
        K, T = (odometry_calibration(path) if "Tr" in keys else object_calibration(path))
    return check_intrinsics(K, f"calibration file {path}"), check_extrinsic(T, f"calibration file {path}")


def read_scan(path: PathLike, *, with_reflectance: bool = False) -> np.ndarray:
    """LiDAR points from a KITTI ``.bin`` or a ``.npy`` file (non-finite rows dropped).

    Returns ``(N, 3)`` float32 points, or ``(N, 4)`` with the reflectance as
    the fourth column when ``with_reflectance`` (zeros for an ``(N, 3)``
    ``.npy``).
    """
    path = pathlib.Path(path).expanduser()
    if path.suffix.lower() == ".npy":
        if not path.is_file():
            raise FileNotFoundError(f"scan not found: {path}")
        pts = np.load(path, allow_pickle=False)
        if pts.ndim != 2 or pts.shape[1] < 3 or pts.shape[0] == 0:
            raise DataError(f"scan {path}: expected an (N, 3) or (N, 4) array, got shape {pts.shape}")
        pts = pts[:, :4].astype(np.float32)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if pts.shape[1] == 3:
            pts = np.concatenate([pts, np.zeros((len(pts), 1), np.float32)], axis=1)
    else:
        pts = read_velodyne_bin(path)
    return pts if with_reflectance else np.ascontiguousarray(pts[:, :3])


def kitti_dir_pairs(folder: PathLike, frames: Sequence[str] = ()) -> tuple[list[pathlib.Path], list[pathlib.Path]]:
    """Image and scan paths of a KITTI-layout folder: odometry / object or one raw drive.

    Layouts: ``image_2/NNNNNN.png`` + ``velodyne/NNNNNN.bin`` (odometry
    sequence, object ``training`` folder), or a raw drive's
    ``image_02/data/NNNNNNNNNN.png`` + ``velodyne_points/data/NNNNNNNNNN.bin``.

    Args:
      folder: e.g. ``sequences/00``, an object ``training`` folder or ``2011_09_26/2011_09_26_drive_0005_sync``.
      frames: frame names (``"000042"``, ``"0000000042"``) or numbers; default every frame with both files.
    """
    folder = pathlib.Path(folder).expanduser()
    raw = (folder / "image_02" / "data").is_dir() or (folder / "velodyne_points" / "data").is_dir()
    if raw:
        image_dir, scan_dir, digits = folder / "image_02" / "data", folder / "velodyne_points" / "data", 10
    else:
        image_dir, scan_dir, digits = folder / "image_2", folder / "velodyne", 6
    for d in (image_dir, scan_dir):
        if not d.is_dir():
            raise FileNotFoundError(f"KITTI-layout folder {folder}: {d.relative_to(folder)}/ not found")
    if frames:
        names = [f"{int(f):0{digits}d}" if str(f).isdigit() and len(str(f)) < digits else str(f) for f in frames]
    else:
        names = sorted({p.stem for p in scan_dir.glob("*.bin")} & {p.stem for p in image_dir.glob("*.png")})
        if not names:
            raise FileNotFoundError(f"KITTI-layout folder {folder}: no frame has both {scan_dir.relative_to(folder)}"
                                    f"/*.bin and {image_dir.relative_to(folder)}/*.png")
    return [image_dir / f"{n}.png" for n in names], [scan_dir / f"{n}.bin" for n in names]


# ----------------------------------------------------------------------------- a rig's frames as a data source

RIG_JSON = "rig.json"


def write_rig_folder(folder: PathLike, *, K: np.ndarray, T_cam_lidar: np.ndarray, images: Sequence[PathLike],
                     scans: Sequence[PathLike], note: str = "") -> pathlib.Path:
    """Writes ``folder/rig.json``: one rig's frames (paths) and the extrinsic its records are labelled with.

    The training loop reads such a folder as ``config.data.dataset = "rig"``
    (``config.data.data_dir = folder``), e.g. to fine-tune the stages on a
    user's frames around an extrinsic found without ground truth
    (:mod:`lccnet_jax.adapt`). The file is replaced atomically.

    Args:
      K: ``(3, 3)`` intrinsics, pixels.
      T_cam_lidar: ``(4, 4)`` the extrinsic every record carries (LiDAR -> camera, metres).
      images, scans: one image and one scan file per frame, same order.
      note: where ``T_cam_lidar`` comes from (kept in the file).
    """
    if len(images) != len(scans) or not images:
        raise DataError(f"write_rig_folder: need one scan per image and at least one frame, got {len(images)} images "
                        f"and {len(scans)} scans")
    folder = pathlib.Path(folder).expanduser()
    folder.mkdir(parents=True, exist_ok=True)
    data = {"K": check_intrinsics(K, "K").tolist(), "T_cam_lidar": check_extrinsic(T_cam_lidar, "T_cam_lidar").tolist(),
            "images": [str(pathlib.Path(p).expanduser().resolve()) for p in images],
            "scans": [str(pathlib.Path(p).expanduser().resolve()) for p in scans], "note": note}
    return write_text_atomic(folder / RIG_JSON, json.dumps(data, indent=1))


class RigFrames:
    """The frames of ``folder/rig.json`` as a random-access source of records (the TFDS sources' fields).

    Record ``i``: ``image`` (RGB uint8), ``points_cam`` (the scan outside the
    ego box, moved into the camera by the folder's ``T_cam_lidar``),
    ``reflectance`` (zeros where the scan has none), ``K``, ``T_cam_lidar``.
    Frames are read on first use and kept (a rig's adaptation set is a few
    frames).

    Raises:
      FileNotFoundError: no ``rig.json`` in ``folder``, or a listed file is gone.
      DataError: a malformed ``rig.json``, or a scan with no point outside the ego box.
    """

    def __init__(self, folder: PathLike):
        self.folder = pathlib.Path(folder).expanduser()
        path = self.folder / RIG_JSON
        if not path.is_file():
            raise FileNotFoundError(f"rig folder {self.folder}: no {RIG_JSON} (write it with data.rig.write_rig_folder)")
        try:
            data = json.loads(path.read_text())
            self.K = check_intrinsics(data["K"], str(path))
            self.T_cam_lidar = check_extrinsic(data["T_cam_lidar"], str(path))
            self.images, self.scans = [pathlib.Path(p) for p in data["images"]], [pathlib.Path(p) for p in data["scans"]]
        except (ValueError, KeyError, TypeError) as err:
            raise DataError(f"rig folder {path}: malformed ({type(err).__name__}: {err})") from None
        if len(self.images) != len(self.scans) or not self.images:
            raise DataError(f"rig folder {path}: {len(self.images)} images but {len(self.scans)} scans")
        self._cache: dict[int, dict] = {}

    def __len__(self) -> int:
        return len(self.images)

    def __repr__(self) -> str:  # grain compares reprs when it restores an iterator: no absolute paths
        return f"RigFrames({len(self)} frames)"

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"{self!r}: record {index} out of range")
        if index not in self._cache:
            from lccnet_jax.data.kitti import make_frame, read_image_rgb

            scan_path = self.scans[index]
            frame = make_frame(read_image_rgb(self.images[index]), read_scan(scan_path, with_reflectance=True),
                               self.K, self.T_cam_lidar, sequence="rig", frame_id=self.images[index].stem,
                               source=scan_path)
            self._cache[index] = {
                "image": frame.image, "points_cam": frame.points_cam, "reflectance": frame.reflectance, "K": self.K,
                "T_cam_lidar": self.T_cam_lidar, "sequence": "rig", "frame_id": frame.frame_id,
            }
        return self._cache[index]
