"""How frames become a padded batch: the one builder for training, evaluation and calibration.

One example (numpy; ``P`` = ``num_points``, canvas ``(Hc, Wc)``)::

    {"image":       (Hc, Wc, 3) uint8   RGB, native image at the top-left, zeros right/bottom
     "native_hw":   (2,) int32          native (height, width)
     "points_cam":  (P, 3) float32      cloud in the camera frame, metres (padding rows 0)
     "valid":       (P,) bool           False on padding rows
     "K":           (3, 3) float32      intrinsics, pixels (unchanged by the canvas)
     "T_cam_lidar": (4, 4) float32      extrinsic (ground truth, or calibration's initial guess)
     "index":       () int64            record index (the decalibration CSV's ``id``)}

A batch stacks examples along a leading axis ``B`` (:func:`stack_batch`). The
grain pipeline (:mod:`lccnet_jax.data.pipeline`), evaluation on frame readers
(:func:`frame_batches`), calibration and the random batches of
:mod:`lccnet_jax.data.random_data` all build examples with
:func:`make_example` and stack them with :func:`stack_batch`; a short batch
is brought to the compiled size with :func:`pad_batch`.

Points: a cloud with ``N <= P`` points keeps them all in order, followed by
``P - N`` zero rows with ``valid = False``; a cloud with ``N > P`` keeps a
random subset of ``P`` points (without replacement, in scan order) drawn from
the example's generator.
"""

from __future__ import annotations

from typing import Iterable, Iterator, Sequence

import numpy as np

from lccnet_jax.data.record import Frame
from lccnet_jax.errors import ConfigError, DataError
from lccnet_jax.geometry import CANVAS_HW

BATCH_KEYS = ("image", "native_hw", "points_cam", "valid", "K", "T_cam_lidar", "index")


def fit_points(
    points: np.ndarray, rng: np.random.Generator | None, *, num_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """Pads or randomly crops a cloud to exactly ``num_points`` rows.

    Args:
      points: ``(N, 3)`` float32.
      rng: draws the kept subset when ``N > num_points`` (unused otherwise).
      num_points: P.

    Returns:
      ``points`` ``(P, 3)`` float32 and ``valid`` ``(P,)`` bool. ``N <= P``: the
      N points in order, then zero rows marked invalid. ``N > P``: P distinct
      points in their original order, all valid.
    """
    n = points.shape[0]
    out = np.zeros((num_points, 3), dtype=np.float32)
    valid = np.zeros((num_points,), dtype=bool)
    if n <= num_points:
        out[:n] = points
        valid[:n] = True
    else:
        keep = np.sort(rng.choice(n, size=num_points, replace=False))
        out[:] = points[keep]
        valid[:] = True
    return out, valid


def as_rgb(image: np.ndarray) -> np.ndarray:
    """An ``(H, W)`` uint8 grey image (a grey camera) as ``(H, W, 3)``, three equal channels; anything else as it is."""
    image = np.asarray(image)
    return np.repeat(image[..., None], 3, axis=-1) if image.ndim == 2 and image.dtype == np.uint8 else image


def place_on_canvas(image: np.ndarray, *, canvas_hw: tuple[int, int]) -> np.ndarray:
    """``(H, W, 3)`` uint8 at the top-left of a zero ``(Hc, Wc, 3)`` canvas."""
    h, w = image.shape[:2]
    if h > canvas_hw[0] or w > canvas_hw[1]:
        raise DataError(f"image of {h}x{w} does not fit the {canvas_hw[0]}x{canvas_hw[1]} canvas")
    canvas = np.zeros((canvas_hw[0], canvas_hw[1], 3), dtype=np.uint8)
    canvas[:h, :w] = image
    return canvas


def make_example(
    image: np.ndarray,
    points_cam: np.ndarray,
    *,
    K: np.ndarray,
    T_cam_lidar: np.ndarray,
    index: int,
    num_points: int,
    canvas_hw: tuple[int, int],
    rng: np.random.Generator,
) -> dict:
    """One example of the batch contract (see the module docstring).

    Args:
      image: ``(H, W, 3)`` uint8 RGB, at most the canvas.
      points_cam: ``(N, 3)`` cloud in the camera frame, metres.
      K: ``(3, 3)`` intrinsics; T_cam_lidar: ``(4, 4)`` extrinsic.
      index: the record index.
      num_points, canvas_hw: the fixed cloud size and image canvas.
      rng: draws the kept points of a cloud larger than ``num_points``.
    """
    points, valid = fit_points(np.asarray(points_cam, np.float32), rng, num_points=num_points)
    return {
        "image": place_on_canvas(image, canvas_hw=canvas_hw),
        "native_hw": np.array(image.shape[:2], dtype=np.int32),
        "points_cam": points,
        "valid": valid,
        "K": np.asarray(K, np.float32),
        "T_cam_lidar": np.asarray(T_cam_lidar, np.float32),
        "index": np.int64(index),
    }


def stack_batch(examples: Sequence[dict]) -> dict:
    """One batch: every field of the examples stacked along a new leading axis ``B = len(examples)``.

    Args:
      examples: at least one example of :func:`make_example` (the same keys and per-key shapes).

    Returns:
      ``{key: (B, ...) array}`` with the examples' dtypes.
    """
    if not examples:
        raise ValueError("stack_batch: need at least one example")
    return {k: np.stack([e[k] for e in examples]) for k in examples[0]}


def stack_examples(examples: Iterable[dict], *, batch_size: int) -> Iterator[dict]:
    """Batches of ``batch_size`` stacked examples, in order; the last may be smaller."""
    buf: list[dict] = []
    for example in examples:
        buf.append(example)
        if len(buf) == batch_size:
            yield stack_batch(buf)
            buf = []
    if buf:
        yield stack_batch(buf)


def pad_batch(batch: dict, batch_size: int) -> tuple[dict, np.ndarray]:
    """A short batch brought to ``batch_size`` rows (one compiled shape).

    The last row is repeated; an empty batch (a process whose block of the
    last evaluation batch is empty) gets zero rows. Padding rows are never
    scored: use the mask.

    Args:
      batch: stacked arrays with a leading axis ``n <= batch_size`` (``n`` may be 0).
      batch_size: the compiled batch size.

    Returns:
      ``(padded, mask)``; ``mask (batch_size,)`` is True on the ``n`` real rows.
    """
    n = len(next(iter(batch.values())))
    if n > batch_size:
        raise ValueError(f"batch of {n} examples exceeds batch_size {batch_size}")
    mask = np.arange(batch_size) < n
    if n == batch_size:
        return batch, mask

    def pad(v: np.ndarray) -> np.ndarray:
        v = np.asarray(v)
        fill = np.repeat(v[-1:], batch_size - n, axis=0) if n else np.zeros((batch_size,) + v.shape[1:], v.dtype)
        return np.concatenate([v, fill])

    return {k: pad(v) for k, v in batch.items()}, mask


def frame_batches(
    frames: Iterable[Frame],
    *,
    batch_size: int,
    num_points: int,
    canvas_hw: tuple[int, int] = CANVAS_HW,
    seed: int = 0,
) -> Iterator[dict]:
    """Batches from an iterable of frames (KITTI readers, synthetic scenes; record index = position).

    Clouds larger than ``num_points`` are cropped to a subset drawn from
    ``default_rng([seed, index])``, as the evaluation pipeline does; the last
    batch may be smaller.
    """
    if batch_size < 1 or num_points < 1:
        raise ConfigError(f"batch_size and num_points must be >= 1, got {batch_size}, {num_points}")
    examples = (
        make_example(frame.image, frame.points_cam, K=frame.K, T_cam_lidar=frame.T_cam_lidar, index=index,
                     num_points=num_points, canvas_hw=canvas_hw, rng=np.random.default_rng([seed, index]))
        for index, frame in enumerate(frames)
    )
    return stack_examples(examples, batch_size=batch_size)
