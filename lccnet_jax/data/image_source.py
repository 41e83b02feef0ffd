"""Which camera image a frame carries: its own, another frame's, or none (the image-reliance check).

Host code. A calibration network that matches the camera against the LiDAR
must fail when each frame is given another scene's image; one that reads the
answer from the depth image alone does not notice. :class:`ImageSource`
wraps any random-access source of frames (a TFDS data source of record
dicts, a KITTI reader of :class:`~lccnet_jax.data.record.Frame`) and replaces
the image of record ``i``:

- ``"own"``: unchanged;
- ``"shifted"``: the image of record ``(i + shift) % n``, resized to record
  ``i``'s image size when the two differ (``cv2.INTER_AREA``);
- ``"blank"``: a uniform grey image (128) of record ``i``'s size.

The cloud, ``K`` and ``T_cam_lidar`` stay record ``i``'s, so the same
decalibrations apply. The image dependence of a stage (docs/EVALUATION.md)
is ``D = (E_wrong - E_own) / (E_before - E_own)`` of the median error after
it: 0 = the image is unused, 1 = with another scene's image nothing is
corrected (:func:`image_dependence`).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from lccnet_jax.data.record import Frame
from lccnet_jax.errors import ConfigError

IMAGE_SOURCES = ("own", "shifted", "blank")
BLANK_GREY = 128


def _resized(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if image.shape[:2] == tuple(hw):
        return image
    return cv2.resize(image, (int(hw[1]), int(hw[0])), interpolation=cv2.INTER_AREA)


class ImageSource:
    """A random-access source whose record ``i`` carries the image chosen by ``mode``.

    Args:
      source: ``len(source)`` and ``source[i]`` -> a record dict with an
        ``"image"`` ``(H, W, 3)`` uint8 entry, or a :class:`Frame`.
      mode: one of :data:`IMAGE_SOURCES`.
      shift: with ``"shifted"``, record ``i`` gets record ``(i + shift) % n``'s
        image; must not be a multiple of ``n`` (that would be its own).

    Raises:
      ConfigError: unknown mode, or a shift that gives a record its own image.
    """

    def __init__(self, source, mode: str, *, shift: int = 7):
        if mode not in IMAGE_SOURCES:
            raise ConfigError(f"image source must be one of {', '.join(IMAGE_SOURCES)}, got {mode!r}")
        n = len(source)
        if mode == "shifted" and (n < 2 or shift % n == 0):
            raise ConfigError(f"image shift {shift} gives each of the {n} records its own image; "
                              "use a shift that is not a multiple of the record count (and >= 2 records)")
        self.source, self.mode, self.shift = source, mode, int(shift)
        # What the pipeline names a source by, and the TFDS shard layout that its errors name (record_file).
        self.dataset_info = getattr(source, "dataset_info", None)
        self.data_source = getattr(source, "data_source", None)

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, index: int):
        record = self.source[index]
        if self.mode == "own":
            return record
        own = record.image if isinstance(record, Frame) else record["image"]
        if self.mode == "blank":
            image = np.full_like(own, BLANK_GREY)
        else:
            other = self.source[(int(index) + self.shift) % len(self.source)]
            image = _resized(other.image if isinstance(other, Frame) else other["image"], own.shape[:2])
        if isinstance(record, Frame):
            return dataclasses.replace(record, image=np.ascontiguousarray(image))
        return {**record, "image": np.ascontiguousarray(image)}

    def __iter__(self):
        for index in range(len(self)):
            yield self[index]

    def __repr__(self) -> str:
        return f"ImageSource({self.source!r}, mode={self.mode!r}, shift={self.shift})"


def image_dependence(before: float, own: float, wrong: float) -> float:
    """``(wrong - own) / (before - own)``: the share of the correction lost without the right image.

    Args:
      before: median error before the stage.
      own: median error after it with each frame's own image.
      wrong: median error after it with another scene's image.

    Returns:
      The dependence (NaN when the stage corrects nothing with its own image,
      ``before <= own``).
    """
    gain = float(before) - float(own)
    return float("nan") if gain <= 0 else (float(wrong) - float(own)) / gain
