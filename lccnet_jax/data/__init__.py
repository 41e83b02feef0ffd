"""Data sources: KITTI readers and the frame record they all yield."""

from lccnet_jax.data.kitti import (
    EGO_HALF_EXTENT_M,
    KittiObject,
    KittiOdometry,
    KittiRaw,
    make_frame,
    outside_ego_box,
    read_image_rgb,
    read_velodyne_bin,
)
from lccnet_jax.data.kitti_calib import (
    cam2_from_projection,
    object_calibration,
    odometry_calibration,
    raw_calibration,
    read_calib_file,
)
from lccnet_jax.data.record import Frame

__all__ = [
    "EGO_HALF_EXTENT_M",
    "Frame",
    "KittiObject",
    "KittiOdometry",
    "KittiRaw",
    "cam2_from_projection",
    "make_frame",
    "object_calibration",
    "odometry_calibration",
    "outside_ego_box",
    "raw_calibration",
    "read_calib_file",
    "read_image_rgb",
    "read_velodyne_bin",
]
