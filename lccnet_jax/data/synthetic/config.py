"""Sensor constants and the static configuration of the synthetic generator.

Static host-side configuration (numpy constants, a frozen dataclass); nothing
here is traced.

The camera and the LiDAR copy KITTI: the intrinsics and the LiDAR -> cam2
extrinsic are the real 2011_09_26 calibration, embedded as numbers so that the
generator needs no file. Source of the numbers: rows ``P2`` and ``Tr`` of the
KITTI odometry ``calib.txt`` of sequence 03 (the official odometry
calibration), which equal the object-benchmark calibration of the 2011_09_26
drives (the tests' KITTI sample, ``kitti/odometry/sequences/90/calib.txt``,
carries the same rows). As in the KITTI readers,
``T_cam2_velo = T2 @ Tr`` with ``T2`` a pure x-translation of
``P2[0, 3] / P2[0, 0]`` metres, and ``K = P2[:3, :3]``.

Pixel convention (shared with :func:`lccnet_jax.geometry.depth_image`): pixel
``(row i, column j)`` covers ``u in [j, j + 1)``, ``v in [i, i + 1)`` where
``(u, v, 1) ~ K p``; camera rays go through the cell centres ``(j + 0.5, i + 0.5)``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# P2 row of calib.txt (3x4, pixels), 2011_09_26 calibration.
KITTI_P2 = np.array(
    [
        [7.215377000000e02, 0.000000000000e00, 6.095593000000e02, 4.485728000000e01],
        [0.000000000000e00, 7.215377000000e02, 1.728540000000e02, 2.163791000000e-01],
        [0.000000000000e00, 0.000000000000e00, 1.000000000000e00, 2.745884000000e-03],
    ],
    dtype=np.float64,
)
# Tr row of calib.txt (3x4): velodyne -> rectified cam0, metres.
KITTI_TR = np.array(
    [
        [2.347736981471e-04, -9.999441545438e-01, -1.056347781105e-02, -2.796816941295e-03],
        [1.044940741659e-02, 1.056535364138e-02, -9.998895741176e-01, -7.510879138296e-02],
        [9.999453885620e-01, 1.243653783865e-04, 1.045130299567e-02, -2.721327964059e-01],
    ],
    dtype=np.float64,
)
KITTI_IMAGE_HW = (375, 1242)
KITTI_K = KITTI_P2[:, :3].copy()


def _kitti_t_cam2_velo() -> np.ndarray:
    T2 = np.eye(4)
    T2[0, 3] = KITTI_P2[0, 3] / KITTI_P2[0, 0]
    Tr = np.eye(4)
    Tr[:3, :] = KITTI_TR
    return T2 @ Tr


KITTI_T_CAM2_VELO = _kitti_t_cam2_velo()
KITTI_T_CAM2_VELO.setflags(write=False)
KITTI_K.setflags(write=False)


# Velodyne HDL-64E beam elevations as commonly tabulated for the sensor (its
# manual's nominal layout): an upper block of 32 lasers from +2.0 deg down in
# 1/3-deg steps and a lower block of 32 from -8.83 deg down in 1/2-deg steps.
HDL64E_ELEVATIONS_DEG = np.concatenate([2.0 - np.arange(32) / 3.0, -8.83 - 0.5 * np.arange(32)])
HDL64E_ELEVATIONS_DEG.setflags(write=False)
BEAM_LAYOUTS = ("uniform", "hdl64e")


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """Static (hashable) options of the generator; one compilation per config.

    Attributes:
      image_hw: image ``(height, width)`` in pixels. ``K`` is KITTI's, scaled by
        ``width / 1242`` in x and ``height / 375`` in y.
      num_beams: LiDAR beams, evenly spaced from ``elevation_max_deg`` (beam 0)
        down to ``elevation_min_deg``.
      elevation_max_deg: elevation of the top beam, degrees.
      elevation_min_deg: elevation of the bottom beam, degrees.
      azimuth_step_deg: horizontal step, degrees; ``360 / step`` columns per
        beam (rounded), azimuth rising from -180 deg (behind) through 0 deg
        (forward, LiDAR +x) counter-clockwise seen from above.
      max_range_m: farther hits give no return, metres.
      min_range_m: nearer hits give no return, metres.
      range_noise_m: standard deviation of the Gaussian range noise, metres.
      lidar_height_m: LiDAR origin above the road before the ego tilt, metres.
      image_noise: standard deviation of the per-pixel sensor noise, in 8-bit
        grey levels.
      beam_layout: ``"uniform"`` (``num_beams`` evenly spaced between the two
        elevations) or ``"hdl64e"`` (the HDL-64E's two blocks,
        :data:`HDL64E_ELEVATIONS_DEG`; needs ``num_beams = 64`` and ignores
        the elevation fields).
      lidar_height_spread_m: per-scene LiDAR height ``lidar_height_m +- this``.
      ego_tilt_deg: per-scene ego pitch and roll, each ``+- this``, degrees.
      ego_yaw_deg: per-scene heading relative to the street, ``+- this``, degrees.
      rig_translation_m: per-scene camera offset from KITTI's mount, each
        camera axis ``+- this``, metres (0: every scene has KITTI's
        ``T_cam2_velo``).
      rig_rotation_deg: per-scene camera rotation from KITTI's mount about
        each camera axis, ``+- this``, degrees.
      vegetation: probability that a facade is a hedge or a tree line.
      open_road: probability that a scene is an open road between vegetation
        and grass verges.
    """

    image_hw: tuple[int, int] = KITTI_IMAGE_HW
    num_beams: int = 64
    elevation_max_deg: float = 2.0
    elevation_min_deg: float = -24.9
    azimuth_step_deg: float = 0.16
    max_range_m: float = 120.0
    min_range_m: float = 0.9
    range_noise_m: float = 0.02
    lidar_height_m: float = 1.73
    image_noise: float = 2.0
    beam_layout: str = "uniform"
    lidar_height_spread_m: float = 0.0
    ego_tilt_deg: float = 1.0
    ego_yaw_deg: float = 3.0
    rig_translation_m: float = 0.0
    rig_rotation_deg: float = 0.0
    vegetation: float = 0.0
    open_road: float = 0.0

    def __post_init__(self):
        hw = tuple(self.image_hw)
        if len(hw) != 2 or not all(isinstance(v, (int, np.integer)) and v >= 8 for v in hw):
            raise ValueError(f"SyntheticConfig.image_hw must be two ints >= 8 (height, width), got {self.image_hw!r}")
        object.__setattr__(self, "image_hw", (int(hw[0]), int(hw[1])))
        if not (isinstance(self.num_beams, (int, np.integer)) and self.num_beams >= 2):
            raise ValueError(f"SyntheticConfig.num_beams must be an int >= 2, got {self.num_beams!r}")
        if not (-90.0 < self.elevation_min_deg < self.elevation_max_deg < 90.0):
            raise ValueError(
                "SyntheticConfig needs -90 < elevation_min_deg < elevation_max_deg < 90, got "
                f"{self.elevation_min_deg} and {self.elevation_max_deg}"
            )
        if not (0.01 <= self.azimuth_step_deg <= 10.0):
            raise ValueError(f"SyntheticConfig.azimuth_step_deg must be in [0.01, 10] degrees, got {self.azimuth_step_deg}")
        if not (0.0 <= self.min_range_m < self.max_range_m):
            raise ValueError(
                f"SyntheticConfig needs 0 <= min_range_m < max_range_m, got {self.min_range_m}, {self.max_range_m}"
            )
        if not (0.0 <= self.range_noise_m <= 1.0):
            raise ValueError(f"SyntheticConfig.range_noise_m must be in [0, 1] metres, got {self.range_noise_m}")
        if not (0.5 <= self.lidar_height_m <= 5.0):
            raise ValueError(f"SyntheticConfig.lidar_height_m must be in [0.5, 5] metres, got {self.lidar_height_m}")
        if not (0.0 <= self.image_noise <= 50.0):
            raise ValueError(f"SyntheticConfig.image_noise must be in [0, 50] grey levels, got {self.image_noise}")
        if self.beam_layout not in BEAM_LAYOUTS:
            raise ValueError(f"SyntheticConfig.beam_layout must be one of {BEAM_LAYOUTS}, got {self.beam_layout!r}")
        if self.beam_layout == "hdl64e" and self.num_beams != HDL64E_ELEVATIONS_DEG.size:
            raise ValueError(f"SyntheticConfig.beam_layout='hdl64e' has 64 beams, got num_beams={self.num_beams}")
        for field, hi in (("lidar_height_spread_m", 1.0), ("ego_tilt_deg", 10.0), ("ego_yaw_deg", 180.0),
                          ("rig_translation_m", 2.0), ("rig_rotation_deg", 30.0), ("vegetation", 1.0),
                          ("open_road", 1.0)):
            value = getattr(self, field)
            if not (0.0 <= value <= hi):
                raise ValueError(f"SyntheticConfig.{field} must be in [0, {hi}], got {value}")
        if self.lidar_height_m - self.lidar_height_spread_m < 0.5:
            raise ValueError(
                "SyntheticConfig: lidar_height_m - lidar_height_spread_m must be >= 0.5 m, got "
                f"{self.lidar_height_m} - {self.lidar_height_spread_m}"
            )

    @property
    def num_azimuths(self) -> int:
        """LiDAR columns per beam (2250 at the default 0.16 deg)."""
        return int(round(360.0 / self.azimuth_step_deg))

    @property
    def num_rays(self) -> int:
        """LiDAR rays per scan, ``num_beams * num_azimuths``."""
        return self.num_beams * self.num_azimuths

    @property
    def K(self) -> np.ndarray:
        """``(3, 3)`` float64 intrinsics for ``image_hw`` (KITTI's, scaled)."""
        sx = self.image_hw[1] / KITTI_IMAGE_HW[1]
        sy = self.image_hw[0] / KITTI_IMAGE_HW[0]
        return np.diag([sx, sy, 1.0]) @ KITTI_K

    @property
    def T_cam_lidar(self) -> np.ndarray:
        """``(4, 4)`` float64 KITTI ``T_cam2_velo``: every scene's extrinsic without a rig spread, the mean mount with one."""
        return KITTI_T_CAM2_VELO.copy()

    @property
    def scene_variation(self):
        """The per-scene draws as the scene sampler takes them (:class:`scene.SceneVariation`)."""
        from lccnet_jax.data.synthetic.scene import SceneVariation

        return SceneVariation(lidar_height_m=self.lidar_height_spread_m, tilt_deg=self.ego_tilt_deg,
                              yaw_deg=self.ego_yaw_deg, rig_translation_m=self.rig_translation_m,
                              rig_rotation_deg=self.rig_rotation_deg, vegetation=self.vegetation,
                              open_road=self.open_road)

    def beam_elevations_rad(self) -> np.ndarray:
        """``(num_beams,)`` float64 beam elevations, top beam first, radians."""
        if self.beam_layout == "hdl64e":
            return np.deg2rad(HDL64E_ELEVATIONS_DEG.astype(np.float64))
        return np.deg2rad(np.linspace(self.elevation_max_deg, self.elevation_min_deg, self.num_beams))

    def azimuths_rad(self) -> np.ndarray:
        """``(num_azimuths,)`` float64 column azimuths, from -pi upwards, radians."""
        n = self.num_azimuths
        return -np.pi + (np.arange(n) + 0.5) * (2.0 * np.pi / n)


def small_config(**overrides) -> SyntheticConfig:
    """A cheap configuration for tests: a 1/3-size image, the full LiDAR.

    Args:
      **overrides: any :class:`SyntheticConfig` field.
    """
    return SyntheticConfig(**{"image_hw": (125, 414), **overrides})
