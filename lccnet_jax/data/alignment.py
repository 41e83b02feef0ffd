"""Edge alignment between a camera image and a LiDAR scan (numpy + OpenCV).

A calibration-quality score that needs no ground truth: at a correct
extrinsic, LiDAR depth discontinuities (object silhouettes) project onto
image edges. The score is the mean image-gradient magnitude at the projected
discontinuity points divided by the mean over the whole image, so 1 means
"no better than a random pixel" and larger is better aligned.

Definitions (what the functions compute, exactly):

- Scan-line neighbours are consecutive points of the cloud (a KITTI scan, and
  a synthetic one, is stored beam by beam with the azimuth rising), kept when
  their azimuths differ by at most ``max_azimuth_gap_deg`` and their
  elevations by at most ``max_elevation_gap_deg``.
- A pair is a discontinuity when the ranges differ by at least
  ``max(min_jump_m, min_jump_ratio * nearer_range)``; the nearer point (the
  silhouette side) is the edge point.
- Gradient: grey = 0.299 R + 0.587 G + 0.114 B; 3x3 Sobel in x and y
  (border reflected without repeating the edge pixel, OpenCV's default);
  magnitude ``sqrt(gx^2 + gy^2)``; then a 3x3 maximum filter (border
  replicated) so that a point one pixel off an edge still counts.
- Projection: ``p_cam = R p + t``, then the project's visibility rule
  (:func:`lccnet_jax.geometry.visible_mask`: beyond the near plane, pixel
  ``(floor(u), floor(v))`` inside the image).
"""

from __future__ import annotations

import cv2
import numpy as np

from lccnet_jax.geometry.projection import project_points, visible_mask


def scanline_edges(
    points_lidar: np.ndarray,
    *,
    min_jump_m: float = 1.0,
    min_jump_ratio: float = 0.1,
    max_azimuth_gap_deg: float = 1.0,
    max_elevation_gap_deg: float = 0.3,
) -> np.ndarray:
    """Marks the foreground point of each depth discontinuity along the scan lines.

    Args:
      points_lidar: ``(N, 3)`` points in the LiDAR frame, in scan order, metres.
      min_jump_m: smallest range jump counted, metres.
      min_jump_ratio: smallest range jump counted, as a fraction of the nearer range.
      max_azimuth_gap_deg: largest azimuth step between scan-line neighbours.
      max_elevation_gap_deg: largest elevation step between scan-line neighbours.

    Returns:
      ``(N,)`` bool, True at edge points.

    Raises:
      ValueError: ``points_lidar`` is not ``(N, 3)``.
    """
    points = np.asarray(points_lidar, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points_lidar must be (N, 3), got shape {points.shape}")
    points = points[:, :3]
    rng = np.linalg.norm(points, axis=1)
    azimuth = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    elevation = np.degrees(np.arcsin(np.clip(points[:, 2] / np.maximum(rng, 1e-9), -1.0, 1.0)))
    d_az = np.abs((np.diff(azimuth) + 180.0) % 360.0 - 180.0)
    d_el = np.abs(np.diff(elevation))
    near = np.minimum(rng[:-1], rng[1:])
    jump = np.abs(np.diff(rng)) >= np.maximum(min_jump_m, min_jump_ratio * near)
    pair = (d_az <= max_azimuth_gap_deg) & (d_el <= max_elevation_gap_deg) & jump
    edges = np.zeros(points.shape[0], dtype=bool)
    first_nearer = rng[:-1] < rng[1:]
    edges[:-1] |= pair & first_nearer
    edges[1:] |= pair & ~first_nearer
    return edges


def gradient_magnitude(image_rgb: np.ndarray) -> np.ndarray:
    """Sobel gradient magnitude of the grey image, widened by a 3x3 maximum filter.

    Args:
      image_rgb: ``(H, W, 3)`` uint8 RGB.

    Returns:
      ``(H, W)`` float32, grey levels per pixel.
    """
    image_rgb = np.asarray(image_rgb)
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise ValueError(f"image_rgb must be (H, W, 3), got shape {image_rgb.shape}")
    rgb = image_rgb.astype(np.float32)
    grey = 0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REFLECT_101)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REFLECT_101)
    magnitude = np.sqrt(gx * gx + gy * gy)
    return cv2.dilate(magnitude, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)


def edge_alignment_score(
    image_rgb: np.ndarray,
    points_lidar: np.ndarray,
    K: np.ndarray,
    T_cam_lidar: np.ndarray,
    *,
    edges: np.ndarray | None = None,
    **edge_options,
) -> float:
    """Mean gradient at projected LiDAR discontinuities over the image mean.

    Args:
      image_rgb: ``(H, W, 3)`` uint8 RGB.
      points_lidar: ``(N, 3)`` LiDAR-frame points in scan order, metres.
      K: ``(3, 3)`` intrinsics, pixels.
      T_cam_lidar: ``(4, 4)`` extrinsic to score.
      edges: ``(N,)`` bool edge mask; computed with :func:`scanline_edges`
        (and ``edge_options``) when None. It does not depend on the extrinsic,
        so pass it when scoring many extrinsics.
      **edge_options: keyword options of :func:`scanline_edges`.

    Returns:
      The score (> 1 when discontinuities sit on image edges more than a
      random pixel does).

    Raises:
      ValueError: bad shapes, or no edge point projects into the image.
    """
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_cam_lidar, dtype=np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"K must be (3, 3) and T_cam_lidar (4, 4), got {K.shape} and {T.shape}")
    points = np.asarray(points_lidar, dtype=np.float64)
    if edges is None:
        edges = scanline_edges(points, **edge_options)
    edges = np.asarray(edges, dtype=bool)
    if edges.shape != (points.shape[0],):
        raise ValueError(f"edges must be ({points.shape[0]},) bool, got shape {edges.shape}")
    grad = gradient_magnitude(image_rgb)
    H, W = grad.shape
    p = points[edges, :3] @ T[:3, :3].T + T[:3, 3]
    uv, z = project_points(p, K)
    inside = visible_mask(uv, z, image_hw=(H, W))
    if not inside.any():
        raise ValueError(
            f"edge_alignment_score: none of the {int(edges.sum())} discontinuity points projects into the "
            f"{H}x{W} image"
        )
    u, v = np.floor(uv[inside]).astype(np.int64).T
    sampled = grad[v, u]
    return float(sampled.mean() / max(float(grad.mean()), 1e-12))
