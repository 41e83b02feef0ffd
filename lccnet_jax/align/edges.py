"""Edge features on both sides of the alignment: LiDAR depth jumps and the image edge field.

LiDAR side (host, numpy): a point is an edge point when it is the near side
of a range discontinuity, i.e. a neighbour along its beam or in the adjacent
beam, at nearly the same azimuth, is farther by more than a threshold
(Levinson & Thrun, "Automatic Online Calibration of Cameras and Lasers", RSS
2013, score points by the same along-beam range differences). It depends on
the scan only, never on the extrinsic, so it is computed once per scan.

Image side (host, numpy + OpenCV): Canny edges of the Gaussian-blurred grey
image, their Euclidean distance transform in pixels, lightly smoothed. The
projected edge points sample it bilinearly (:mod:`lccnet_jax.align.sampling`),
which makes the alignment score continuous in the pose. One field per blur
level of the coarse-to-fine schedule.
"""

from __future__ import annotations

import cv2
import numpy as np

from lccnet_jax.errors import DataError


def beam_index(points_lidar: np.ndarray, *, restart_deg: float = 10.0) -> np.ndarray:
    """``(N,)`` int beam (ring) of each point of a scan in scan order.

    Within a beam the azimuth moves monotonically (KITTI HDL-64E scans, the
    synthetic LiDAR: beam-major). A new beam starts where consecutive points'
    azimuths differ by more than pi (a full sweep wrapping around) or step
    back, against the scan's main direction, by more than ``restart_deg``
    (a scan cropped to a sector restarting at its first azimuth).
    """
    az = np.arctan2(points_lidar[:, 1], points_lidar[:, 0])
    raw = np.diff(az)
    step = np.mod(raw + np.pi, 2 * np.pi) - np.pi
    direction = np.sign(np.median(step)) if len(step) else 1.0
    new = (np.abs(raw) > np.pi) | (direction * step < -np.deg2rad(restart_deg))
    return np.r_[0, np.cumsum(new)][: len(az)]  # an empty scan has no beam


def _nearest_in_beam(az: np.ndarray, beam: np.ndarray, target_beam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the point of ``target_beam`` nearest in azimuth to each point, and that azimuth gap (-1, inf if none)."""
    n = len(az)
    idx = np.full(n, -1, np.int64)
    gap = np.full(n, np.inf)
    for b in np.unique(target_beam):
        src = np.flatnonzero(target_beam == b)
        cand = np.flatnonzero(beam == b)
        if len(cand) == 0 or len(src) == 0:
            continue
        order = cand[np.argsort(az[cand])]
        sorted_az = az[order]
        pos = np.searchsorted(sorted_az, az[src])
        best_gap = np.full(len(src), np.inf)
        best = np.full(len(src), -1, np.int64)
        for k in (pos - 1, pos):  # the neighbours on both sides, wrapping around
            j = order[k % len(order)]
            g = np.abs(np.mod(az[j] - az[src] + np.pi, 2 * np.pi) - np.pi)
            better = g < best_gap
            best_gap[better], best[better] = g[better], j[better]
        idx[src], gap[src] = best, best_gap
    return idx, gap


ALONG_BEAM, ACROSS_BEAM = 0, 1


def lidar_edge_pairs(
    points_lidar: np.ndarray,
    *,
    min_jump_m: float = 0.5,
    min_jump_ratio: float = 0.05,
    across_beam_ratio: float = 0.3,
    max_azimuth_gap_deg: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The neighbouring returns of one scan that straddle a silhouette (host, numpy).

    A pair of neighbouring returns ``(i, j)`` marks a silhouette when ``j`` is
    farther than ``i`` by more than a threshold and ``|az_j - az_i| <=
    max_azimuth_gap_deg`` (true neighbours, not across a gap). Neighbours:

    - along the beam, ``j = i - 1`` or ``i + 1`` in the same beam
      (:func:`beam_index`), threshold ``max(min_jump_m, min_jump_ratio * r_i)``:
      the left / right silhouettes of objects;
    - across beams, ``j`` the point of the beam above or below nearest in
      azimuth, threshold ``max(min_jump_m, across_beam_ratio * r_i)`` (larger,
      because consecutive beams on flat ground already differ by
      ``~ r^2 * dtheta / h``): the tops and bottoms of objects, without which
      vertical offsets are barely observable.

    The silhouette itself lies somewhere between the two rays.

    Args:
      points_lidar: ``(N, 3)`` LiDAR-frame points, metres, in scan order.
      min_jump_m: smallest range jump, metres.
      min_jump_ratio: smallest along-beam jump relative to ``r_i``.
      across_beam_ratio: smallest across-beam jump relative to ``r_i``.
      max_azimuth_gap_deg: largest azimuth difference of neighbours, degrees.

    Returns:
      ``near``, ``far``: ``(M,)`` int64 indices of the near and the far
      return of each pair, ordered along-beam pairs (previous, then next
      neighbour), then across-beam pairs (beam below in index, then above),
      each in scan order of ``near``.
      ``kind``: ``(M,)`` int32, ``ALONG_BEAM`` (0: a roughly vertical
      silhouette in the image) or ``ACROSS_BEAM`` (1: roughly horizontal).
    """
    p = np.asarray(points_lidar, dtype=np.float64)
    if p.ndim != 2 or p.shape[-1] != 3:
        raise DataError(f"points_lidar must have shape (N, 3), got {p.shape}")
    n = len(p)
    r = np.linalg.norm(p, axis=1)
    az = np.arctan2(p[:, 1], p[:, 0])
    beam = beam_index(p)
    max_gap = np.deg2rad(max_azimuth_gap_deg)
    along = np.maximum(min_jump_m, min_jump_ratio * r)
    across = np.maximum(min_jump_m, across_beam_ratio * r)
    near, far, kind = [], [], []
    for shift in (1, -1):
        j = np.clip(np.arange(n) - shift, 0, n - 1)
        gap = np.abs(np.mod(az[j] - az + np.pi, 2 * np.pi) - np.pi)
        ok = (np.arange(n) - shift >= 0) & (np.arange(n) - shift < n)
        i = np.flatnonzero(ok & (beam[j] == beam) & (gap <= max_gap) & (r[j] - r > along))
        near.append(i), far.append(j[i]), kind.append(np.full(len(i), ALONG_BEAM, np.int32))
    for step in (1, -1):
        j, gap = _nearest_in_beam(az, beam, beam + step)
        ok = j >= 0
        j = np.where(ok, j, 0)
        i = np.flatnonzero(ok & (gap <= max_gap) & (r[j] - r > across))
        near.append(i), far.append(j[i]), kind.append(np.full(len(i), ACROSS_BEAM, np.int32))
    return np.concatenate(near), np.concatenate(far), np.concatenate(kind)


def lidar_edge_points(points_lidar: np.ndarray, *, across_beam: str = "near", **thresholds
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Silhouette points of one scan from its depth jumps (host, numpy): one per :func:`lidar_edge_pairs` pair.

    An along-beam silhouette lies between the two rays, so such a pair gives
    the point at the near range ``r_i`` on the bisector of the two ray
    directions (the near return itself lies inside the object by up to one
    azimuth step, which shrinks every silhouette and biases the depth axis).
    An across-beam pair gives the near return itself: on the synthetic scenes
    the bisector there moved the optimum by ~3 cm vertically, the near return
    by < 1 cm (benchmarks/bench_align.py).

    Args:
      points_lidar: ``(N, 3)`` LiDAR-frame points, metres, in scan order.
      across_beam: ``"near"`` (the near return, the default) or ``"bisector"``
        (across-beam pairs placed on the bisector too; docs/ALIGN.md, "Where the
        bias comes from").
      **thresholds: :func:`lidar_edge_pairs`'s jump and gap thresholds.

    Returns:
      ``points``: ``(M, 3)`` float32 LiDAR-frame silhouette points, in the
      order of :func:`lidar_edge_pairs`.
      ``kind``: ``(M,)`` int32, ``ALONG_BEAM`` or ``ACROSS_BEAM``.
    """
    if across_beam not in ("near", "bisector"):
        raise ValueError(f"across_beam must be 'near' or 'bisector', got {across_beam!r}")
    near, far, kind = lidar_edge_pairs(points_lidar, **thresholds)
    p = np.asarray(points_lidar, dtype=np.float64)
    r = np.linalg.norm(p, axis=1)
    bis = p[near] / r[near, None] + p[far] / r[far, None]
    bis = bis / np.linalg.norm(bis, axis=1, keepdims=True) * r[near, None]
    out = bis if across_beam == "bisector" else np.where((kind == ALONG_BEAM)[:, None], bis, p[near])
    return out.astype(np.float32).reshape(-1, 3), kind


def lidar_silhouette_segments(points_lidar: np.ndarray, *, samples: int = 7, **thresholds) -> tuple[np.ndarray, np.ndarray]:
    """Where each silhouette of one scan can lie: a chord across the gap between its two returns (host, numpy).

    A pair of :func:`lidar_edge_pairs` says only that the silhouette passes
    between its near ray and its far ray: anywhere in the angular gap (one
    azimuth step along a beam, one beam step across beams). The segment runs
    at the near range ``r_i`` from the near return ``p_i`` to the far ray's
    direction, ``samples`` points evenly spaced; the alignment lets the image
    edge cross the segment anywhere (the minimum of the edge distance over
    the samples), so no place inside the gap is favoured.

    Args:
      points_lidar: ``(N, 3)`` LiDAR-frame points, metres, in scan order.
      samples: points per segment, >= 2; the first is the near return.
      **thresholds: :func:`lidar_edge_pairs`'s jump and gap thresholds.

    Returns:
      ``segments``: ``(M, samples, 3)`` float32 LiDAR-frame points, in the
      order of :func:`lidar_edge_pairs`.
      ``kind``: ``(M,)`` int32, ``ALONG_BEAM`` or ``ACROSS_BEAM``.
    """
    if samples < 2:
        raise ValueError(f"samples must be >= 2, got {samples}")
    near, far, kind = lidar_edge_pairs(points_lidar, **thresholds)
    p = np.asarray(points_lidar, dtype=np.float64)
    r = np.linalg.norm(p, axis=1)
    a = p[near]
    b = p[far] / r[far, None] * r[near, None]
    s = np.linspace(0.0, 1.0, samples)[None, :, None]
    return (a[:, None] + s * (b - a)[:, None]).astype(np.float32).reshape(-1, samples, 3), kind


def grey_image(image: np.ndarray) -> np.ndarray:
    """``(H, W)`` float32 grey levels in [0, 255] of an ``(H, W, 3)`` RGB or ``(H, W)`` uint8 image."""
    image = np.asarray(image)
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    return image.astype(np.float32)


def edge_distance_field(
    grey: np.ndarray,
    *,
    blur_px: float,
    edge_percentile: float = 85.0,
) -> np.ndarray:
    """Distance (pixels) from each pixel to the nearest image edge of each orientation, at one blur level.

    Steps: Gaussian blur with standard deviation ``blur_px`` (at least 1 px),
    Canny with hysteresis thresholds ``(0.5, 1) * P`` where ``P`` is the
    ``edge_percentile`` percentile of the blurred image's gradient magnitude;
    the edge pixels are split by gradient direction into channel 0
    (``|gx| >= |gy| / 2``: roughly vertical edges, matched by ``ALONG_BEAM``
    LiDAR points) and channel 1 (``|gy| >= |gx| / 2``: roughly horizontal,
    matched by ``ACROSS_BEAM``; diagonals are in both), then
    ``cv2.distanceTransform`` (L2, exact) per channel, averaged with the same
    computed on the image turned by 180 degrees (removes Canny's half-pixel
    tie bias), then a Gaussian of ``blur_px / 4`` (at least 0.5 px) to round
    off the ridges between edges. Matching by orientation keeps a silhouette
    from being pulled onto crossing texture edges.

    Args:
      grey: ``(H, W)`` float grey image in [0, 255].
      blur_px: blur standard deviation, pixels; larger keeps only coarse edges.
      edge_percentile: gradient-magnitude percentile of the Canny high threshold.

    Returns:
      ``(H, W, 2)`` float32 distances in pixels (pixel ``(i, j)`` is the value
      at the pixel centre ``(u, v) = (j + 0.5, i + 0.5)``).
    """
    sigma = max(float(blur_px), 1.0)
    blurred = cv2.GaussianBlur(grey.astype(np.float32), (0, 0), sigma)
    # Canny's non-maximum suppression breaks the tie of a step between two
    # pixels to one side, which depends on the edge's polarity: a half-pixel
    # bias. The same on the image turned by 180 degrees breaks it the other
    # way; the mean of both distance maps is centred on the step.
    dist = 0.5 * (_canny_distance(blurred, edge_percentile) + _canny_distance(blurred[::-1, ::-1], edge_percentile)[::-1, ::-1])
    smooth = max(sigma / 4.0, 0.5)
    return np.stack([cv2.GaussianBlur(np.ascontiguousarray(dist[..., c]), (0, 0), smooth) for c in range(2)], -1).astype(np.float32)


def _canny_distance(blurred: np.ndarray, edge_percentile: float) -> np.ndarray:
    blurred = np.ascontiguousarray(blurred)
    gx = cv2.Sobel(blurred, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(blurred, cv2.CV_32F, 0, 1, ksize=3)
    high = max(float(np.percentile(np.hypot(gx, gy), edge_percentile)), 1e-3)
    edges = cv2.Canny(gx.astype(np.int16), gy.astype(np.int16), 0.5 * high, high, L2gradient=True) > 0
    out = []
    for channel in (edges & (np.abs(gx) >= 0.5 * np.abs(gy)), edges & (np.abs(gy) >= 0.5 * np.abs(gx))):
        if not channel.any():
            out.append(np.full(blurred.shape, float(max(blurred.shape)), np.float32))
        else:
            out.append(cv2.distanceTransform((~channel).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE))
    return np.stack(out, -1)


def pad_point_sets(arrays, *, size: int | None = None, minimum: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Point sets of different lengths as one ``(F, n, 3)`` float32 array (zero rows after each set) and ``(F, n)`` validity.

    ``n`` is ``size`` when given (longer sets keep their first ``size`` points), else the smallest power of two
    that holds the longest set and is at least ``minimum`` (few compiled shapes).
    """
    if size is None:
        size = max(minimum, 1 << int(np.ceil(np.log2(max(max((len(a) for a in arrays), default=1), 1)))))
    out = np.zeros((len(arrays), size, 3), np.float32)
    valid = np.zeros((len(arrays), size), bool)
    for i, a in enumerate(arrays):
        a = np.asarray(a)[:size, :3]
        out[i, : len(a)] = a
        valid[i, : len(a)] = True
    return out, valid
