"""Exact changes of a frame's rig: a virtual camera rotation and a crop that moves the principal point.

Host code: numpy and OpenCV.

Every frame of a KITTI day shares one extrinsic, so a network trained on one
day can read the decalibration off the depth image alone (the LiDAR's ring
pattern and ground plane sit where that one extrinsic puts them) and never
look at the camera. These transforms give each training example a rig of its
own while keeping its label exact:

- :func:`rotate_camera`: the camera turned by ``R_new_cam`` about its centre.
  A rotation about the projection centre needs no depth: the new image is the
  old one warped by the homography ``K R K^-1`` (Hartley & Zisserman,
  *Multiple View Geometry*, 2nd ed., sec. 8.4.2), and the cloud and the
  extrinsic move with it: ``points_new = R points_cam``, ``T_new_lidar = R
  T_cam_lidar``. Pixels the old image does not cover are filled by
  reflection (``cv2.BORDER_REFLECT_101``), not black: a black wedge would show
  the network ``R`` itself, and with it the shortcut back.
- :func:`crop_image`: a window of the image, its intrinsics with the
  principal point moved by the window's corner (``c_x - x0``, ``c_y - y0``);
  the cloud and the extrinsic are unchanged. It varies the principal point and
  the image size, as cameras of other days and rigs do.

A translation of the camera has no such exact form from one image (it needs
the scene's depth everywhere, with occlusions): the LiDAR mount's translation
varies only in the synthetic per-scene-rig scenes.

:func:`change_rig` draws both for one training example from its generator;
:class:`RotatedRigs` gives each record of an evaluation source a fixed camera
rotation of its own (the check that a network follows the camera, not the day).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from lccnet_jax.data.record import Frame
from lccnet_jax.errors import ConfigError
from lccnet_jax.geometry import euler_xyz_to_matrix


def rotation_from_euler_deg(angles_deg) -> np.ndarray:
    """``Rz @ Ry @ Rx`` ``(3, 3)`` float64 of angles ``(rx, ry, rz)`` in degrees (:func:`geometry.euler_xyz_to_matrix`)."""
    return np.asarray(euler_xyz_to_matrix(np.deg2rad(np.asarray(angles_deg, np.float32))), np.float64)


def rotation_homography(K: np.ndarray, R_new_cam: np.ndarray) -> np.ndarray:
    """``K R K^-1`` ``(3, 3)``: maps a pixel of the old camera to the new camera's (homogeneous)."""
    K = np.asarray(K, np.float64)
    return K @ np.asarray(R_new_cam, np.float64) @ np.linalg.inv(K)


def rotate_camera(
    image: np.ndarray, points_cam: np.ndarray, K: np.ndarray, T_cam_lidar: np.ndarray, R_new_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frame seen by the camera turned by ``R_new_cam`` about its centre.

    Args:
      image: ``(H, W, 3)`` uint8 RGB (or ``(H, W)``).
      points_cam: ``(N, 3)`` cloud in the old camera frame, metres.
      K: ``(3, 3)`` intrinsics, pixels (kept).
      T_cam_lidar: ``(4, 4)`` old extrinsic.
      R_new_cam: ``(3, 3)`` rotation from the old camera frame to the new one.

    Returns:
      ``(image_new, points_new, T_new_lidar)``: the image warped by ``K R K^-1``
      (bilinear, same size and dtype, uncovered pixels filled by reflection),
      ``R @ points_cam`` (float32) and ``[R | 0] @ T_cam_lidar`` (float64).
    """
    R = np.asarray(R_new_cam, np.float64)
    h, w = image.shape[:2]
    warped = cv2.warpPerspective(image, rotation_homography(K, R), (w, h), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_REFLECT_101)
    points_new = (np.asarray(points_cam, np.float64) @ R.T).astype(np.float32)
    M = np.eye(4)
    M[:3, :3] = R
    return warped, points_new, M @ np.asarray(T_cam_lidar, np.float64)


def crop_image(image: np.ndarray, K: np.ndarray, *, x0: int, y0: int, width: int, height: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """The window ``[y0, y0 + height) x [x0, x0 + width)`` of ``image`` and its intrinsics.

    Returns:
      ``(window, K_window)``: a contiguous copy and ``K`` with
      ``c_x - x0``, ``c_y - y0`` (float64).
    """
    h, w = image.shape[:2]
    if not (0 <= x0 and 0 <= y0 and width >= 1 and height >= 1 and x0 + width <= w and y0 + height <= h):
        raise ValueError(f"crop window x0={x0} y0={y0} {width}x{height} does not fit a {w}x{h} image")
    K_window = np.asarray(K, np.float64).copy()
    K_window[0, 2] -= x0
    K_window[1, 2] -= y0
    return np.ascontiguousarray(image[y0 : y0 + height, x0 : x0 + width]), K_window


def check_rig_change(*, max_rotation_deg: float, max_crop: float) -> None:
    """Raises ConfigError naming the argument unless ``0 <= max_rotation_deg <= 30`` and ``0 <= max_crop < 0.5``."""
    if not 0.0 <= max_rotation_deg <= 30.0:
        raise ConfigError(f"rig rotation must be in [0, 30] deg per axis, got {max_rotation_deg!r}")
    if not 0.0 <= max_crop < 0.5:
        raise ConfigError(f"rig crop must be a fraction in [0, 0.5) of each image side, got {max_crop!r}")


def change_rig(
    image: np.ndarray,
    points_cam: np.ndarray,
    K: np.ndarray,
    T_cam_lidar: np.ndarray,
    rng: np.random.Generator,
    *,
    max_rotation_deg: float,
    max_crop: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One example's rig change: a camera rotation, then a crop, both drawn from ``rng``.

    Args:
      image, points_cam, K, T_cam_lidar: the frame (see :func:`rotate_camera`).
      rng: the example's generator.
      max_rotation_deg: each of ``(rx, ry, rz)`` uniform in ``[-max, max]``
        degrees (0: no rotation, nothing drawn).
      max_crop: up to this fraction of the width and of the height removed,
        each uniform, the window's corner uniform over what remains (0: no
        crop, nothing drawn).

    Returns:
      ``(image, points_cam, K, T_cam_lidar)`` of the changed rig; the label of
      the training step (the calibrated cloud ``points_cam``) stays exact.
    """
    check_rig_change(max_rotation_deg=max_rotation_deg, max_crop=max_crop)
    if max_rotation_deg > 0:
        R = rotation_from_euler_deg(rng.uniform(-max_rotation_deg, max_rotation_deg, size=3))
        image, points_cam, T_cam_lidar = rotate_camera(image, points_cam, K, T_cam_lidar, R)
    if max_crop > 0:
        h, w = image.shape[:2]
        width = w - int(rng.integers(0, int(max_crop * w) + 1))
        height = h - int(rng.integers(0, int(max_crop * h) + 1))
        x0, y0 = int(rng.integers(0, w - width + 1)), int(rng.integers(0, h - height + 1))
        image, K = crop_image(image, K, x0=x0, y0=y0, width=width, height=height)
    return image, points_cam, K, T_cam_lidar


class RotatedRigs:
    """A random-access source whose record ``i`` is seen by its camera turned by a fixed random rotation.

    The evaluation's rig-change check: each record's rotation has angles
    uniform in ``[-max_rotation_deg, max_rotation_deg]`` per axis, drawn from
    ``default_rng([seed, i])``, so a record always gets the same one. The
    image, the cloud and the extrinsic (the truth) move with it
    (:func:`rotate_camera`); nothing else changes.

    Args:
      source: ``len(source)`` and ``source[i]`` -> a record dict (``image``,
        ``points_cam``, ``K``, ``T_cam_lidar``) or a :class:`~lccnet_jax.data.record.Frame`.
      max_rotation_deg: per axis, degrees (> 0).
      seed: the draws' seed.
    """

    def __init__(self, source, *, max_rotation_deg: float, seed: int = 0):
        check_rig_change(max_rotation_deg=max_rotation_deg, max_crop=0.0)
        self.source, self.max_rotation_deg, self.seed = source, float(max_rotation_deg), int(seed)
        self.dataset_info = getattr(source, "dataset_info", None)  # the source's name and shard layout, for errors
        self.data_source = getattr(source, "data_source", None)

    def __len__(self) -> int:
        return len(self.source)

    def rotation(self, index: int) -> np.ndarray:
        """``(3, 3)`` the rotation of record ``index``'s camera."""
        rng = np.random.default_rng([self.seed, int(index)])
        return rotation_from_euler_deg(rng.uniform(-self.max_rotation_deg, self.max_rotation_deg, size=3))

    def __getitem__(self, index: int):
        record = self.source[index]
        R = self.rotation(index)
        frame = isinstance(record, Frame)
        get = (lambda k: getattr(record, k)) if frame else record.__getitem__
        image, points_cam, T = rotate_camera(get("image"), get("points_cam"), get("K"), get("T_cam_lidar"), R)
        changed = {"image": image, "points_cam": points_cam, "T_cam_lidar": T}
        return dataclasses.replace(record, **changed) if frame else {**record, **changed}

    def __iter__(self):
        for index in range(len(self)):
            yield self[index]

    def __repr__(self) -> str:
        return f"RotatedRigs({self.source!r}, max_rotation_deg={self.max_rotation_deg}, seed={self.seed})"
