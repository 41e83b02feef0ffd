"""Host wrapper: a seed in, a :class:`Frame` out, like the KITTI readers.

The jitted renderer is compiled once per :class:`SyntheticConfig` (cached).
Frames carry ``sequence = "synthetic"`` and ``frame_id = str(seed)``; the
cloud keeps the rays with a return, minus the ego box, exactly as
:func:`lccnet_jax.data.kitti.make_frame` does for a real scan.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from lccnet_jax.data.kitti import make_frame, outside_ego_box
from lccnet_jax.data.record import Frame
from lccnet_jax.data.synthetic import scene as scene_lib
from lccnet_jax.data.synthetic.config import SyntheticConfig
from lccnet_jax.data.synthetic.render import render_seed

SEQUENCE = "synthetic"
MAX_SEED = 2**31 - 1


@dataclasses.dataclass(frozen=True)
class SyntheticLabels:
    """Ground truth that a real frame does not have (for tests and inspection).

    Attributes:
      pixel_id: ``(H, W)`` int32 primitive id per pixel (0 = sky).
      pixel_category: ``(H, W)`` int32 category per pixel (``scene.CATEGORY_NAMES``).
      pixel_depth: ``(H, W)`` float32 camera-frame depth, metres (0 = sky).
      point_id: ``(N,)`` int32 primitive id of each frame point.
      point_range_clean: ``(N,)`` float32 noise-free range of each point, metres.
      scene: the :class:`Scene` as numpy arrays.
    """

    pixel_id: np.ndarray
    pixel_category: np.ndarray
    pixel_depth: np.ndarray
    point_id: np.ndarray
    point_range_clean: np.ndarray
    scene: scene_lib.Scene


@functools.lru_cache(maxsize=8)
def jitted_renderer(config: SyntheticConfig, *, batched: bool = False):
    """The compiled ``seed -> arrays`` function for ``config`` (vmapped over seeds if ``batched``)."""
    fn = functools.partial(render_seed, config=config)
    return jax.jit(jax.vmap(fn) if batched else fn)


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"synthetic_frame: seed must be an int, got {type(seed).__name__} {seed!r}")
    if not 0 <= int(seed) <= MAX_SEED:
        raise ValueError(f"synthetic_frame: seed must be in [0, {MAX_SEED}], got {seed}")
    return int(seed)


def _render(seed, config, keys=None) -> dict:
    """Host copies of the renderer's outputs for ``seed`` (only ``keys`` if given)."""
    seed = _check_seed(seed)
    if not isinstance(config, SyntheticConfig):
        raise ValueError(f"synthetic_frame: config must be a SyntheticConfig, got {type(config).__name__}")
    out = jitted_renderer(config)(np.int32(seed))
    return jax.device_get(out if keys is None else {k: out[k] for k in keys})


def scene_extrinsic(scene, config: SyntheticConfig) -> np.ndarray:
    """``(4, 4)`` float64 ``T_cam_lidar`` of a rendered scene: its rig perturbation times KITTI's mount."""
    delta = np.asarray(scene.rig_delta, np.float64)
    if np.array_equal(delta, np.eye(4)):
        return config.T_cam_lidar
    return delta @ config.T_cam_lidar


def _frame(seed: int, out: dict, config: SyntheticConfig) -> tuple[Frame, np.ndarray, np.ndarray]:
    """The frame, the rays with a return and the ego-box mask over those rays' points."""
    hit = out["lidar_hit"]
    points = out["lidar_points"][hit]
    scan = np.concatenate([points, out["lidar_reflectance"][hit, None]], axis=1).astype(np.float32)
    frame = make_frame(out["image"], scan, config.K, scene_extrinsic(out["scene"], config), sequence=SEQUENCE,
                       frame_id=str(seed))
    return frame, hit, outside_ego_box(points)


def synthetic_frame_and_labels(seed: int, *, config: SyntheticConfig = SyntheticConfig()) -> tuple[Frame, SyntheticLabels]:
    """Renders scene ``seed`` and returns the frame and its ground-truth labels.

    Args:
      seed: int in ``[0, 2**31 - 1]``; the same seed gives the same frame.
      config: generator options.

    Returns:
      ``(frame, labels)``; ``labels.point_id[i]`` belongs to ``frame.points_lidar[i]``.

    Raises:
      ValueError: ``seed`` is not an int in range, or ``config`` is not a
        :class:`SyntheticConfig`.
    """
    out = _render(seed, config)
    frame, hit, keep = _frame(seed, out, config)
    labels = SyntheticLabels(
        pixel_id=out["pixel_id"],
        pixel_category=scene_lib.category_of_id()[out["pixel_id"]],
        pixel_depth=out["pixel_depth"],
        point_id=out["lidar_id"][hit][keep],
        point_range_clean=out["lidar_range_clean"][hit][keep],
        scene=out["scene"],
    )
    return frame, labels


def synthetic_frame(seed: int, *, config: SyntheticConfig = SyntheticConfig()) -> Frame:
    """Renders scene ``seed`` as a :class:`Frame`, without the labels of :func:`synthetic_frame_and_labels`."""
    out = _render(seed, config, keys=("image", "lidar_hit", "lidar_points", "lidar_reflectance", "scene"))
    return _frame(seed, out, config)[0]
