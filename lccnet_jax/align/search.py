"""A global rotation search for a rough guess, scored by silhouette-vs-surface gradient contrast.

The edge alignment (:func:`lccnet_jax.align.refine_extrinsic`) converges
from a few degrees; a tape-measure guess of the mounting is off by up to
about 10 degrees, and at the blur that spans such an error cluttered street
images have an edge near every projected silhouette (docs/ALIGN.md). This
module searches the rotation exhaustively instead, with a score that clutter
does not reward:

- **Contrast score** (:func:`contrast_score`, pure ``jnp``): per frame, the
  mean image-gradient magnitude at the projected LiDAR silhouette points
  (:func:`lccnet_jax.align.edges.lidar_edge_points`) over the mean at the
  projected points of the whole scan (a fixed subsample). Silhouettes that
  land on image edges while the scan's surfaces (road, walls) land on smooth
  image regions score high; a pose that throws the whole cloud onto foliage
  raises both means and scores about 1. The image's gradient is
  :func:`lccnet_jax.align.score.gradient_magnitude` and the visibility rule
  the project's (:func:`lccnet_jax.geometry.visible_mask`). A frame whose
  visible silhouette points fall below ``min_view_share`` of those visible
  at the reference pose scores 0 (a pose looking away from the scene). The
  score is the mean over frames.
- **Search** (:func:`rotation_search`): every rotation ``S`` of a grid of
  ``step_deg`` over ``+-half_deg`` about the camera's x, y and z axes, applied
  as ``T = [S | 0] @ T_init`` (the translation is left at the guess's), then a
  finer grid around the best. The peak of the contrast score is narrow (about
  a degree), so the grid has to be fine; the scoring is vmapped over poses.

Levinson & Thrun (RSS 2013) score a calibration by image edges at LiDAR
depth discontinuities; the ratio to the scan's other points is this
project's guard against clutter.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lccnet_jax.align.edges import lidar_edge_points, pad_point_sets
from lccnet_jax.align.score import gradient_magnitude, mean_gradient_at
from lccnet_jax.geometry import check_extrinsic, check_intrinsics, project_points, transform_points_np, visible_mask

Array = jax.Array
SURFACE_POINTS = 8192  # scan points per frame for the score's denominator (a fixed, deterministic subsample)
MAX_EDGE_POINTS = 16384


@dataclasses.dataclass(frozen=True)
class ScoreInputs:
    """Per-frame arrays of the contrast score, padded to one length (``F`` frames).

    Attributes:
      edges: ``(F, E, 3)`` silhouette points, LiDAR frame, metres; ``edge_valid`` ``(F, E)``.
      surface: ``(F, S, 3)`` scan points, LiDAR frame; ``surface_valid`` ``(F, S)``.
      gradient: ``(F, H, W)`` gradient magnitude over its image mean.
      min_edges: ``(F,)`` the fewest visible silhouette points a pose may keep per frame.
    """

    edges: np.ndarray
    edge_valid: np.ndarray
    surface: np.ndarray
    surface_valid: np.ndarray
    gradient: np.ndarray
    min_edges: np.ndarray


def _subsample(points: np.ndarray, n: int) -> np.ndarray:
    """Every ``k``-th point (deterministic, in scan order) so that at most ``n`` remain."""
    step = max(1, -(-len(points) // n))
    return points[::step][:n]


def score_inputs(images: Sequence[np.ndarray], clouds: Sequence[np.ndarray], K: np.ndarray, T_ref: np.ndarray, *,
                 min_view_share: float = 0.3) -> ScoreInputs:
    """Host preparation of :func:`contrast_score` (silhouettes, subsample, gradient images).

    Args:
      images: ``(H, W, 3)`` uint8 RGB or ``(H, W)`` uint8 grey per frame, one size.
      clouds: ``(N_i, 3+)`` LiDAR-frame scans in scan order, metres.
      K: ``(3, 3)``; T_ref: ``(4, 4)`` the pose whose visible silhouettes set ``min_edges``.
      min_view_share: share of ``T_ref``'s visible silhouette points a pose must keep in each frame.
    """
    if len(images) != len(clouds) or not images:
        raise ValueError(f"score_inputs: need one scan per image and at least one frame, got {len(images)} images "
                         f"and {len(clouds)} scans")
    K = check_intrinsics(K, "K")
    T_ref = check_extrinsic(T_ref, "T_ref")
    hw = {np.asarray(im).shape[:2] for im in images}
    if len(hw) != 1:
        raise ValueError(f"score_inputs: images of different sizes {sorted(hw)}")
    edges, surface, grads, min_edges = [], [], [], []
    for image, cloud in zip(images, clouds):
        pts = np.asarray(cloud, np.float32)[:, :3]
        e = _subsample(lidar_edge_points(pts)[0][:, :3].astype(np.float32), MAX_EDGE_POINTS)
        edges.append(e)
        surface.append(_subsample(pts, SURFACE_POINTS))
        g = gradient_magnitude(np.asarray(image))
        grads.append(g / max(float(g.mean()), 1e-6))
        seen = int(visible_mask(*project_points(transform_points_np(T_ref, e), K), image_hw=hw.copy().pop()).sum())
        min_edges.append(max(1.0, min_view_share * seen))
    n_e = max(1, max(len(e) for e in edges))
    n_s = max(1, max(len(s) for s in surface))
    E, Ev = pad_point_sets(edges, size=n_e)
    S, Sv = pad_point_sets(surface, size=n_s)
    return ScoreInputs(E, Ev, S, Sv, np.stack(grads).astype(np.float32), np.asarray(min_edges, np.float32))


def contrast_score(T: Array, inputs: ScoreInputs, K: Array) -> Array:
    """Mean over frames of (gradient at silhouettes) / (gradient at scan points) under ``T`` (pure ``jnp``).

    Args:
      T: ``(4, 4)`` ``T_cam_lidar``.
      inputs: :func:`score_inputs`.
      K: ``(3, 3)`` intrinsics.

    Returns:
      Scalar: about 1 when silhouettes fall on image edges no more than the scan's other points do;
      higher is better aligned. A frame keeping fewer than ``min_edges`` visible silhouette points scores 0.
    """
    T = jnp.asarray(T, jnp.float32)
    K = jnp.asarray(K, jnp.float32)

    def frame(E, Ev, S, Sv, G, m):
        edge_mean, edge_count = mean_gradient_at(E, Ev, G, T, K)
        surface_mean, _ = mean_gradient_at(S, Sv, G, T, K)
        return jnp.where(edge_count >= m, edge_mean / jnp.maximum(surface_mean, 1e-3), 0.0)

    per_frame = jax.vmap(frame)(jnp.asarray(inputs.edges), jnp.asarray(inputs.edge_valid), jnp.asarray(inputs.surface),
                                jnp.asarray(inputs.surface_valid), jnp.asarray(inputs.gradient),
                                jnp.asarray(inputs.min_edges))
    return jnp.mean(per_frame)


@jax.jit
def _scores(Ts: Array, inputs_tree, K: Array) -> Array:
    inputs = ScoreInputs(*inputs_tree)
    return jax.vmap(lambda T: contrast_score(T, inputs, K))(Ts)


def score_poses(Ts: np.ndarray, inputs: ScoreInputs, K: np.ndarray, *, chunk: int = 1024) -> np.ndarray:
    """:func:`contrast_score` of ``(P, 4, 4)`` poses, ``chunk`` at a time (one compilation per chunk size)."""
    Ts = np.asarray(Ts, np.float32)
    tree = tuple(jnp.asarray(getattr(inputs, f.name)) for f in dataclasses.fields(ScoreInputs))
    out = []
    for s in range(0, len(Ts), chunk):
        block = Ts[s: s + chunk]
        pad = chunk - len(block) if len(Ts) > chunk else 0
        padded = np.concatenate([block, np.repeat(block[-1:], pad, axis=0)]) if pad else block
        out.append(np.asarray(_scores(jnp.asarray(padded), tree, jnp.asarray(K, jnp.float32)))[: len(block)])
    return np.concatenate(out)


def rotation_grid(half_deg: float, step_deg: float) -> np.ndarray:
    """``(M, 3)`` x, y, z rotation offsets (deg) of the grid ``-half_deg .. half_deg`` in ``step_deg``, zero first."""
    if not (half_deg >= 0 and step_deg > 0):
        raise ValueError(f"rotation_grid: need half_deg >= 0 and step_deg > 0, got {half_deg}, {step_deg}")
    n = int(np.floor(half_deg / step_deg + 1e-9))
    axis = step_deg * np.arange(-n, n + 1)
    grid = np.array(list(itertools.product(axis, axis, axis)), np.float64)
    order = np.argsort(np.abs(grid).sum(axis=1), kind="stable")
    return grid[order]


def rotated(T_init: np.ndarray, offsets_deg: np.ndarray) -> np.ndarray:
    """``(M, 4, 4)``: ``[R_xyz(offset) | 0] @ T_init`` for each row of ``offsets_deg`` (rotations about the camera)."""
    from scipy.spatial.transform import Rotation

    S = np.tile(np.eye(4), (len(offsets_deg), 1, 1))
    S[:, :3, :3] = Rotation.from_euler("xyz", offsets_deg, degrees=True).as_matrix()
    return S @ np.asarray(T_init, np.float64)


@dataclasses.dataclass(frozen=True)
class SearchResult:
    """Result of :func:`rotation_search`.

    Attributes:
      T_cam_lidar: ``(4, 4)`` the best pose found.
      score: its contrast score; score_init: the guess's.
      offset_deg: ``(3,)`` its rotation about x, y, z from the guess (deg).
      poses_scored: how many poses were scored.
    """

    T_cam_lidar: np.ndarray
    score: float
    score_init: float
    offset_deg: np.ndarray
    poses_scored: int


def rotation_search(images: Sequence[np.ndarray], clouds: Sequence[np.ndarray], K: np.ndarray, T_init: np.ndarray, *,
                    half_deg: float = 12.0, step_deg: float = 1.0, fine_step_deg: float = 0.25,
                    min_view_share: float = 0.3) -> SearchResult:
    """The rotation of ``T_init`` (about the camera, translation kept) that maximises :func:`contrast_score`.

    A grid of ``step_deg`` over ``+-half_deg`` per axis, then a grid of
    ``fine_step_deg`` over ``+-step_deg`` around its best. With the defaults
    15625 + 729 poses.
    """
    T_init = check_extrinsic(T_init, "T_init")
    inputs = score_inputs(images, clouds, K, T_init, min_view_share=min_view_share)
    coarse = rotation_grid(half_deg, step_deg)
    scores = score_poses(rotated(T_init, coarse), inputs, K)
    best = coarse[int(np.argmax(scores))]
    fine = best + rotation_grid(step_deg, fine_step_deg)
    fine_scores = score_poses(rotated(T_init, fine), inputs, K)
    k = int(np.argmax(fine_scores))
    T = rotated(T_init, fine[k: k + 1])[0]
    return SearchResult(T, float(fine_scores[k]), float(scores[0]), fine[k], len(coarse) + len(fine))


FINE_LEVELS_PX = (8.0, 4.0, 2.0)  # the edge alignment's blur levels after the search: the coarse ones reward clutter


def refine_from_guess(images: Sequence[np.ndarray], clouds: Sequence[np.ndarray], K: np.ndarray, T_guess: np.ndarray,
                      *, search_deg: float = 12.0, **align_options):
    """A rough guess to a refined extrinsic: :func:`rotation_search`, then the edge alignment at its fine levels.

    Args:
      images, clouds, K: as :func:`lccnet_jax.align.refine_extrinsic`.
      T_guess: ``(4, 4)`` guessed ``T_cam_lidar`` (rotation within about ``search_deg`` per axis).
      search_deg: half-width of the rotation search per axis; 0 = none (the alignment from ``T_guess``
        with its default levels).
      align_options: more options of :func:`lccnet_jax.align.refine_extrinsic`.

    Returns:
      ``(align_result, search_result)``; ``search_result`` is None when ``search_deg == 0``.
    """
    from lccnet_jax import align  # the package's name, so that one replacement of it serves every caller

    if search_deg <= 0:
        return align.refine_extrinsic(list(images), list(clouds), K, T_guess, **align_options), None
    found = rotation_search(images, clouds, K, T_guess, half_deg=search_deg)
    align_options.setdefault("blur_levels_px", FINE_LEVELS_PX)
    return align.refine_extrinsic(list(images), list(clouds), K, found.T_cam_lidar, **align_options), found
