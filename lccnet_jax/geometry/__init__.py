"""Pure-jnp geometry: quaternions, SE(3), decalibrations, projection, input preparation.

Nothing here touches files, Flax or configs; every function but the host
checks of a user's ``K`` and ``T`` (:mod:`lccnet_jax.geometry.checks`, numpy)
is jit- and vmap-safe and broadcasts over leading batch axes. The project's rules live
here once: which points are visible (:func:`visible_mask`, with
:func:`project_points`; both also take numpy arrays and keep them numpy for
host-side code), the rotation angle of a quaternion
(:func:`quat_rotation_angle`), and what a valid camera matrix and rigid
extrinsic are (:func:`check_intrinsics`, :func:`check_extrinsic`; numpy, for
inputs a user gives).
"""

from lccnet_jax.geometry.checks import check_extrinsic, check_intrinsics, transform_points_np
from lccnet_jax.geometry.decalibration import (
    decalibration_from_params,
    init_from_params,
    sample_decalibration,
    sample_decalibration_params,
)
from lccnet_jax.geometry.preprocess import (
    CANVAS_HW,
    DEPTH_SCALE_M,
    IMAGENET_MEAN,
    IMAGENET_STD,
    NETWORK_HW,
    RESAMPLE_MODES,
    depth_input,
    native_mask,
    normalize_image,
    pad_to_canvas,
    prepare_depth,
    prepare_rgb,
    resize_bilinear,
)
from lccnet_jax.geometry.motion import SPIN_HZ, deskew_points, sweep_time
from lccnet_jax.geometry.projection import NEAR_PLANE_M, depth_image, project_points, visible_mask
from lccnet_jax.geometry.quaternion import (
    matrix_to_quat,
    quat_angle,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_rotation_angle,
    quat_to_matrix,
)
from lccnet_jax.geometry.se3 import (
    euler_xyz_to_matrix,
    roll_pitch_yaw,
    se3_compose,
    se3_from_euler,
    se3_from_rt,
    se3_from_tq,
    se3_inverse,
    se3_to_tq,
    so3_exp,
    so3_log,
    transform_points,
)

__all__ = [
    "CANVAS_HW", "DEPTH_SCALE_M", "IMAGENET_MEAN", "IMAGENET_STD", "NEAR_PLANE_M", "NETWORK_HW",
    "SPIN_HZ", "check_extrinsic", "check_intrinsics", "deskew_points", "sweep_time", "transform_points_np",
    "decalibration_from_params", "depth_image", "euler_xyz_to_matrix", "init_from_params",
    "matrix_to_quat", "native_mask", "normalize_image", "pad_to_canvas", "prepare_depth", "depth_input", "RESAMPLE_MODES",
    "prepare_rgb", "project_points", "quat_angle", "quat_conjugate", "quat_multiply",
    "quat_normalize", "quat_rotation_angle", "quat_to_matrix", "resize_bilinear", "roll_pitch_yaw",
    "sample_decalibration", "sample_decalibration_params", "se3_compose", "se3_from_euler",
    "se3_from_rt", "se3_from_tq", "se3_inverse", "se3_to_tq", "so3_exp", "so3_log", "transform_points", "visible_mask",
]
