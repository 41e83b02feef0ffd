"""Input pipeline: a TFDS data source -> grain -> fixed-shape numpy batches.

What each step receives (``make_dataset``; ``B`` = batch size, ``P`` =
``num_points``, canvas ``(Hc, Wc)`` = ``canvas_hw``, default 384x1280)::

    {"image":       (B, Hc, Wc, 3) uint8   RGB, native image at the top-left, zeros right/bottom
     "native_hw":   (B, 2) int32           native (height, width) of each image
     "points_cam":  (B, P, 3) float32      calibrated cloud in the camera frame, metres
     "valid":       (B, P) bool            False on padding rows (whose points are 0)
     "K":           (B, 3, 3) float32      intrinsics, pixels (unchanged by the canvas)
     "T_cam_lidar": (B, 4, 4) float32      ground-truth extrinsic (KITTI T_cam2_velo)
     "index":       (B,) int64             record index in the split (the CSV ``id``)}

Decisions:

- Decalibration is sampled ON DEVICE inside the train step
  (:func:`lccnet_jax.geometry.sample_decalibration`); the pipeline only
  supplies calibrated clouds. Evaluation looks up its fixed decalibration by
  ``index`` in the CSV of :mod:`lccnet_jax.data.decal_csv`.
- Points: a cloud with ``N <= P`` points keeps them all in order, followed by
  ``P - N`` zero rows with ``valid = False``. A cloud with ``N > P`` keeps a
  random subset of ``P`` points without replacement (in scan order), drawn from
  the example's RNG. KITTI HDL-64 scans keep at most about 125k points after
  the ego filter, so ``P = 131072`` never crops them.
- RNG: training shuffles globally with ``seed`` (grain ``IndexSampler``) and
  draws colour jitter and crops from grain's per-example generator,
  ``Philox(seed + i)`` with ``i`` the (global) position in the sampled stream
  (so a record gets new jitter each epoch, a resumed iterator repeats
  exactly, and the sharding changes nothing).
  Evaluation does not shuffle, has no jitter, and draws crops from
  ``default_rng([seed, record index])``: the same frame always gets the same
  subset, whatever the batching or sharding.
- Colour jitter (train only) follows torchvision's ``ColorJitter(brightness=0.1,
  contrast=0.1, saturation=0.1)``: factors ``U(0.9, 1.1)``, applied in a random
  order, each clipped to [0, 255]; computed in float32 and rounded once at the
  end (:func:`color_jitter`).
- Decoding: the PNG is decoded by the TFDS data source (OpenCV) inside
  ``source[i]``, i.e. in grain's reader threads of each worker process.
- Batches: the sampled stream (grain ``IndexSampler``: record order, or a
  new shuffle each epoch when training) is cut into *global* batches of
  ``B = batch_size * shard_count`` consecutive positions; global batch ``k``
  holds positions ``k B ... k B + B - 1``.
- Sharding: ``shard_index`` / ``shard_count`` (multi-host: ``jax.process_index()``,
  ``jax.process_count()``) give shard ``s`` the contiguous block
  ``k B + s b ... k B + (s + 1) b - 1`` (``b = batch_size``) of every global
  batch, which is the row block ``jax.make_array_from_process_local_data``
  expects of process ``s``. So N processes together feed exactly the batches,
  rows, jitter and crops of one process with the global batch, in the same
  order: training does not depend on the topology. Over one evaluation pass
  the shards are disjoint and together cover every record; each shard yields
  the same number of batches (its block of the last one may be short or empty).
- Training drops an incomplete last global batch (fixed shapes, one
  compilation); evaluation keeps it.
- Each batch is read and prepared as one unit (in one of ``read_threads``
  reader threads; with ``worker_count > 0``, in one worker process), so the
  batches do not depend on the number of workers or threads either.
- ``make_dataset`` returns grain's ``DataLoaderIterator``: ``next(it)`` gives a
  batch; ``it.get_state()`` returns JSON ``bytes`` (store them in the training
  checkpoint) and ``it.set_state(state)`` resumes on a fresh iterator built
  with the same arguments (the same ``worker_count`` included). The state
  counts global batches and names no shard: every process is at the same
  position, so one process's state (the one a checkpoint stores) resumes
  every process, and a run may resume on another number of processes that
  keeps the global batch size.

Bad records (missing keys, wrong shapes or dtypes, non-finite values, an empty
cloud, an image larger than the canvas, a record that cannot be read or
decoded) raise ``DataError`` naming the dataset, the split and the record
index; no sample is silently replaced. One exception, in training only: a
cloud with NaN / Inf points is passed on as it is, and the train step skips
that step's update, logs the record and counts it
(:mod:`lccnet_jax.train.loop`), so that one bad scan does not end a long run.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
import types
from collections.abc import Mapping

import cv2
import grain.python as grain
import numpy as np
from grain import DataLoaderIterator

from lccnet_jax.data.batch import make_example, stack_batch
from lccnet_jax.data.rig_change import change_rig, check_rig_change
from lccnet_jax.errors import ConfigError, DataError
from lccnet_jax.geometry import CANVAS_HW, check_extrinsic, check_intrinsics

PathLike = str | os.PathLike


BUILDERS = {
    "kitti_odometry": ("lccnet_jax.data.tfds_kitti", "KittiOdometryBuilder"),
    "kitti_raw": ("lccnet_jax.data.tfds_kitti", "KittiRawBuilder"),
    "lccnet_synthetic": ("lccnet_jax.data.tfds_synthetic", "LccnetSyntheticBuilder"),
}


# --------------------------------------------------------------------------
# Opening a TFDS source.


def get_builder(name: str, *, data_dir: PathLike, config=None):
    """The TFDS builder ``name`` (``kitti_odometry``, ``kitti_raw``, ``lccnet_synthetic``) on ``data_dir``.

    Args:
      name: builder name.
      data_dir: TFDS data folder (records go to ``data_dir/name/config/version``).
      config: a config name, a ``BuilderConfig`` instance, or None (default config).

    Returns:
      The builder (``array_record``, the builders' default file format).
    """
    if name not in BUILDERS:
        raise ConfigError(f"unknown dataset {name!r}; known: {', '.join(sorted(BUILDERS))}")
    module_name, class_name = BUILDERS[name]
    builder_cls = getattr(importlib.import_module(module_name), class_name)
    return builder_cls(data_dir=os.fspath(data_dir), config=config)


def check_built_config(builder) -> None:
    """Raises when the records on disk were built from other options than ``builder``'s config.

    TFDS identifies a build by config name only; both builders store their
    config's content in ``info.metadata["config"]`` so that a reused name with
    other sequences / sizes is caught instead of silently read.
    """
    config = builder.builder_config
    stored = builder.info.metadata.get("config") if builder.info.metadata is not None else None
    if stored is None or not hasattr(config, "content"):
        return
    expected = json.loads(json.dumps(config.content()))
    if stored != expected:
        raise DataError(
            f"dataset {builder.name} at {builder.data_path} was built with config {config.name!r} = {stored}, "
            f"but the requested config {config.name!r} is {expected}; use another config name or delete that folder"
        )


def open_source(name: str, *, data_dir: PathLike, config=None, split: str, manual_dir: PathLike | None = None):
    """Builds the dataset if needed and returns the data source of one split.

    Args:
      name: ``"kitti_odometry"``, ``"kitti_raw"`` or ``"lccnet_synthetic"``.
      data_dir: TFDS data folder.
      config: config name or ``BuilderConfig`` instance (None: the default).
      split: ``"train"``, ``"validation"`` or ``"test"`` (or a TFDS split
        expression such as ``"train[:100]"``).
      manual_dir: for the KITTI builders, the odometry folder holding ``sequences/`` or the raw folder holding date folders;
        ``sequences/``; unused when the dataset is already built.

    Returns:
      A TFDS ``ArrayRecordDataSource``: ``len(source)`` and ``source[i]`` -> a dict
      of numpy arrays (see :func:`lccnet_jax.data.tfds_kitti.frame_features`).

    Raises:
      ConfigError: unknown dataset or split.
      DataError: the records on disk were built from another config.
      FileNotFoundError: the KITTI manual dir is missing or incomplete, or the
        built record files are gone.
    """
    import tensorflow_datasets as tfds

    from lccnet_jax.data.tfds_writer import prepare_once

    download_config = tfds.download.DownloadConfig(manual_dir=os.fspath(manual_dir)) if manual_dir is not None else None
    builder = prepare_once(lambda: get_builder(name, data_dir=data_dir, config=config), download_config=download_config)
    check_built_config(builder)
    splits = sorted(builder.info.splits.keys())
    if split.split("[")[0] not in splits:
        raise ConfigError(
            f"dataset {name} ({builder.builder_config.name}) has no split {split!r}; splits: {', '.join(splits)}"
        )
    missing = [
        f for info in builder.info.splits.values() for f in info.filenames if not (builder.data_path / f).exists()
    ]
    if missing:
        raise FileNotFoundError(
            f"dataset {name} at {builder.data_path}: record files missing: {', '.join(missing)}; "
            "delete the folder to rebuild"
        )
    return builder.as_data_source(split)


# --------------------------------------------------------------------------
# Per-example host transforms (pure numpy).


def jitter_factors(rng: np.random.Generator, *, brightness: float, contrast: float, saturation: float):
    """Draws ColorJitter parameters: an order of the three ops and their factors.

    Returns:
      ``order`` a permutation of ``("brightness", "contrast", "saturation")``
      and ``factors`` ``{name: f}`` with ``f ~ U(max(0, 1 - s), 1 + s)``.
    """
    strengths = {"brightness": brightness, "contrast": contrast, "saturation": saturation}
    factors = {name: float(rng.uniform(max(0.0, 1.0 - s), 1.0 + s)) for name, s in strengths.items()}
    names = list(strengths)
    order = tuple(names[i] for i in rng.permutation(3))
    return order, factors


def apply_color_jitter(image: np.ndarray, order, factors: Mapping[str, float]) -> np.ndarray:
    """Applies brightness / contrast / saturation factors in ``order``.

    Brightness scales the image; contrast blends it with the mean of its grey
    image; saturation blends each pixel with its grey value (grey =
    0.299 R + 0.587 G + 0.114 B, as torchvision); each step clips to [0, 255]
    (torchvision's float semantics). One rounding to nearest at the end.

    Args:
      image: ``(H, W, 3)`` uint8 RGB.
      order: names of the ops in application order.
      factors: ``{name: factor}``; 1 is the identity.

    Returns:
      ``(H, W, 3)`` uint8.
    """
    x = image.astype(np.float32)
    for name in order:
        f = np.float32(factors[name])
        if name == "brightness":
            x *= f
        elif name == "contrast":
            mean = np.float32(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).mean())
            x *= f
            x += (1.0 - f) * mean
        elif name == "saturation":
            grey = cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)
            grey *= 1.0 - f
            x *= f
            x += grey[..., None]
        else:
            raise ValueError(f"unknown colour jitter op {name!r}")
        np.clip(x, 0.0, 255.0, out=x)
    return cv2.convertScaleAbs(x)  # round to nearest (x >= 0 here), uint8


def color_jitter(
    image: np.ndarray,
    rng: np.random.Generator,
    *,
    brightness: float = 0.1,
    contrast: float = 0.1,
    saturation: float = 0.1,
) -> np.ndarray:
    """torchvision-style ColorJitter of an ``(H, W, 3)`` uint8 image with ``rng``."""
    order, factors = jitter_factors(rng, brightness=brightness, contrast=contrast, saturation=saturation)
    return apply_color_jitter(image, order, factors)


# --------------------------------------------------------------------------
# grain pieces.


class MixedSource:
    """Two record sources as one, the second making up a fixed share of the positions.

    Positions ``[0, k_a n_a)`` are ``first[i % n_a]`` and the next ``k_b n_b``
    are ``second[(i - k_a n_a) % n_b]``, with whole repeat counts ``k_a, k_b >= 1``
    chosen so that the second source's share of the positions is as close as
    they allow to ``share``; the training shuffle then draws that share of every
    epoch from ``second``. A plain random-access source (``len``, ``[i]``), so
    :func:`make_dataset` and its saved states treat it as any other.

    Args:
      first, second: record sources (e.g. :func:`open_source` of two datasets).
      share: the second source's share of the positions, in ``(0, 1)``.
      name: names the mixture in errors and in the iterator state.
    """

    def __init__(self, first, second, *, share: float, name: str):
        if not 0.0 < share < 1.0:
            raise ConfigError(f"the mixed source's share must be in (0, 1), got {share!r}")
        n_a, n_b = len(first), len(second)
        if n_a == 0 or n_b == 0:
            raise DataError(f"{name}: cannot mix an empty source ({n_a} and {n_b} records)")
        ratio = share / (1.0 - share) * n_a / n_b  # k_b / k_a
        self._k_a, self._k_b = (1, max(1, round(ratio))) if ratio >= 1 else (max(1, round(1 / ratio)), 1)
        self._first, self._second, self._n_a, self._n_b = first, second, n_a, n_b
        self.share = self._k_b * n_b / (self._k_a * n_a + self._k_b * n_b)
        self.dataset_info = types.SimpleNamespace(name=name)

    def __len__(self) -> int:
        return self._k_a * self._n_a + self._k_b * self._n_b

    def __repr__(self) -> str:
        return f"MixedSource({self.dataset_info.name}, {self._k_a} x {self._n_a} + {self._k_b} x {self._n_b})"

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"{self.dataset_info.name}: position {index} out of range for {len(self)}")
        split = self._k_a * self._n_a
        return self._first[index % self._n_a] if index < split else self._second[(index - split) % self._n_b]


class FrameRecords(grain.RandomAccessDataSource):
    """A TFDS data source checked record by record, with the record index added.

    ``repr`` names only the dataset, split and length, so that an iterator
    state saved on one machine restores on another (grain compares reprs).
    """

    def __init__(self, source, *, name: str, allow_nonfinite: bool = False):
        self._source = source
        self._name = name
        self._len = len(source)
        self._allow_nonfinite = allow_nonfinite

    def __len__(self) -> int:
        return self._len

    def __repr__(self) -> str:
        return f"FrameRecords({self._name}, {self._len} records)"

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        where = f"{self._name}: record {index}"
        if not 0 <= index < self._len:
            raise IndexError(f"{where} out of range for {self._len} records")
        try:
            record = self._source[index]
        except Exception as err:  # array_record / decoder errors carry no record context
            shard = record_file(self._source, index)
            where = f"{where} ({shard})" if shard else where
            raise DataError(f"{where} cannot be read or decoded ({type(err).__name__}: {err})") from None
        return check_record(record, where=where, index=index, allow_nonfinite=self._allow_nonfinite)


def record_file(source, index: int) -> str | None:
    """``"<file>, record <k> of it"`` for record ``index`` of a TFDS array_record source; None when unknown.

    Reads the shard layout of the array_record source behind the TFDS one
    (``data_source._read_instructions``: file, first record, count per shard).
    """
    shards = getattr(getattr(source, "data_source", None), "_read_instructions", None)
    try:
        first = 0
        for shard in shards or ():
            if index < first + shard.num_records:
                return f"{shard.filename}, record {shard.start + index - first} of it"
            first += shard.num_records
    except (AttributeError, TypeError):
        return None
    return None


def check_record(record: Mapping, *, where: str, index: int, allow_nonfinite: bool = False) -> dict:
    """Validates one decoded record; returns the fields the pipeline uses plus ``index``.

    ``allow_nonfinite``: a cloud with NaN / Inf points passes (training: the
    step detects and skips it); otherwise it is a ``DataError``.
    """
    missing = [k for k in ("image", "points_cam", "K", "T_cam_lidar") if k not in record]
    if missing:
        raise DataError(f"{where}: missing fields {missing} (has {sorted(record)})")
    image = record["image"]
    if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3):
        raise DataError(f"{where}: image must be (H, W, 3) uint8, got {getattr(image, 'shape', type(image))}")
    points = np.asarray(record["points_cam"])
    if points.ndim != 2 or points.shape[1] != 3 or points.dtype != np.float32:
        raise DataError(f"{where}: points_cam must be (N, 3) float32, got {points.shape} {points.dtype}")
    if points.shape[0] == 0:
        raise DataError(f"{where}: empty point cloud")
    if not allow_nonfinite and not np.isfinite(points).all():
        raise DataError(f"{where}: points_cam has NaN or infinite values")
    K = check_intrinsics(record["K"], where)
    T = check_extrinsic(record["T_cam_lidar"], where)
    return {"image": image, "points_cam": points, "K": K, "T_cam_lidar": T, "index": index}


class PrepareExample:
    """Record + generator -> one example of the batch contract (:func:`lccnet_jax.data.batch.make_example`)."""

    def __init__(
        self, *, train: bool, num_points: int, canvas_hw: tuple[int, int], seed: int, jitter: float, name: str,
        rig_rotation_deg: float = 0.0, rig_crop: float = 0.0,
    ):
        self.train = train
        self.rig_rotation_deg, self.rig_crop = float(rig_rotation_deg), float(rig_crop)
        self.num_points = num_points
        self.canvas_hw = tuple(canvas_hw)
        self.seed = seed
        self.jitter = jitter
        self.name = name

    def __call__(self, element: dict, rng: np.random.Generator) -> dict:
        index = element["index"]
        if not self.train:
            rng = np.random.default_rng([self.seed, index])
        image, points, K, T = element["image"], element["points_cam"], element["K"], element["T_cam_lidar"]
        if self.train and (self.rig_rotation_deg > 0 or self.rig_crop > 0):
            image, points, K, T = change_rig(image, points, K, T, rng, max_rotation_deg=self.rig_rotation_deg,
                                             max_crop=self.rig_crop)
        if self.train and self.jitter > 0:
            image = color_jitter(image, rng, brightness=self.jitter, contrast=self.jitter, saturation=self.jitter)
        try:
            return make_example(image, points, K=K, T_cam_lidar=T,
                                index=index, num_points=self.num_points, canvas_hw=self.canvas_hw, rng=rng)
        except DataError as err:
            raise DataError(f"{self.name}: record {index}: {err}") from None


def block_positions(batch: int, *, batch_size: int, shard_index: int, shard_count: int, stream_length: int) -> range:
    """Stream positions of one shard's block of global batch ``batch``.

    Global batch ``k`` holds positions ``[k B, (k + 1) B)`` with
    ``B = batch_size * shard_count``; shard ``s`` takes the contiguous block
    ``[k B + s b, k B + (s + 1) b)`` (``b = batch_size``), cut at
    ``stream_length`` (it may then be short or empty).
    """
    start = batch * batch_size * shard_count + shard_index * batch_size
    return range(min(start, stream_length), min(start + batch_size, stream_length))


class GlobalBatches(grain.RandomAccessDataSource):
    """Item ``k``: this shard's block of global batch ``k``, read and prepared, stacked.

    Args:
      records: a :class:`FrameRecords`.
      stream: the sampled stream, a grain ``IndexSampler`` over ``records``
        (``stream[i]`` -> record key and generator of position ``i``).
      stream_length: number of positions in ``stream`` (``sys.maxsize``: endless).
      prepare: a :class:`PrepareExample`.
      batch_size, shard_index, shard_count: see :func:`block_positions`.
      drop_remainder: drop an incomplete last global batch (training).

    ``repr`` names the records, the stream and the global batch size but no
    shard: an iterator state (a count of global batches) is valid on every
    shard and every topology with this global batch.
    """

    def __init__(self, records, stream, *, stream_length: int, prepare: PrepareExample, batch_size: int,
                 shard_index: int, shard_count: int, drop_remainder: bool):
        self._records, self._stream, self._prepare = records, stream, prepare
        self._layout = dict(batch_size=batch_size, shard_index=shard_index, shard_count=shard_count,
                            stream_length=stream_length)
        self._global_size = batch_size * shard_count
        whole, rest = divmod(stream_length, self._global_size)
        self._len = whole + (1 if rest and not drop_remainder else 0)

    def __len__(self) -> int:
        return self._len

    def __repr__(self) -> str:
        return f"GlobalBatches({self._records!r}, {self._stream!r}, global_batch_size={self._global_size})"

    def _example(self, position: int) -> dict:
        meta = self._stream[position]
        return self._prepare(self._records[meta.record_key], meta.rng)

    def __getitem__(self, batch: int) -> dict[str, np.ndarray]:
        batch = int(batch)
        if not 0 <= batch < self._len:
            raise IndexError(f"global batch {batch} out of range for {self._len} batches")
        examples = [self._example(i) for i in block_positions(batch, **self._layout)]
        if not examples:  # this shard's block of the last evaluation batch is empty: zero rows
            return {k: v[:0] for k, v in stack_batch([self._example(0)]).items()}
        return stack_batch(examples)


def _check_dataset_args(*, batch_size, num_points, shard_index, shard_count, seed, canvas_hw) -> None:
    """:func:`make_dataset`'s argument checks (ConfigError naming the argument)."""
    for arg, value, low in (
        ("batch_size", batch_size, 1),
        ("num_points", num_points, 1),
        ("shard_count", shard_count, 1),
    ):
        if not (isinstance(value, (int, np.integer)) and value >= low):
            raise ConfigError(f"{arg} must be an int >= {low}, got {value!r}")
    if not 0 <= shard_index < shard_count:
        raise ConfigError(f"shard_index must be in [0, {shard_count}), got {shard_index}")
    if not (isinstance(seed, (int, np.integer)) and 0 <= seed < 2**32):
        raise ConfigError(f"seed must be a non-negative 32-bit int, got {seed!r}")
    if len(canvas_hw) != 2 or min(canvas_hw) < 1:
        raise ConfigError(f"canvas_hw must be (height, width), got {canvas_hw!r}")


def make_dataset(
    source,
    *,
    split: str,
    batch_size: int,
    num_points: int,
    seed: int,
    train: bool,
    canvas_hw: tuple[int, int] = CANVAS_HW,
    worker_count: int = 0,
    shard_index: int = 0,
    shard_count: int = 1,
    num_epochs: int | None = None,
    jitter: float = 0.1,
    read_threads: int = 4,
    worker_buffer_size: int = 2,
    rig_rotation_deg: float = 0.0,
    rig_crop: float = 0.0,
) -> DataLoaderIterator:
    """The batch iterator of one split (see the module docstring for the contract).

    Args:
      source: a data source (``len``, ``source[i]`` -> record dict, e.g. from
        :func:`open_source`) or a mapping ``{split: source}`` (as
        ``builder.as_data_source()`` returns).
      split: the split's name: picks from a mapping and names the source in
        errors and in the iterator state.
      batch_size: examples per batch of this shard, ``b``; the global batch
        is ``batch_size * shard_count``.
      num_points: P, points per example after padding / cropping.
      seed: shuffle and augmentation seed, a non-negative 32-bit int.
      train: shuffle, colour jitter and drop incomplete batches; False: record
        order, no jitter, keep the last batch.
      canvas_hw: the fixed image canvas ``(height, width)``.
      worker_count: grain worker processes (0: everything in this process).
      shard_index: this process's shard ``s``: rows ``[s b, (s + 1) b)`` of every
        global batch.
      shard_count: number of shards (processes).
      num_epochs: passes over the data; None: forever when training, one pass
        when evaluating.
      jitter: brightness / contrast / saturation strength (train only).
      read_threads: reader threads per process; each reads, decodes and
        prepares one whole batch, so this is also the number of batches read
        ahead.
      worker_buffer_size: batches buffered per worker process.
      rig_rotation_deg, rig_crop: train only: each example's camera turned
        about its centre by angles up to this many degrees per axis, then
        cropped by up to this fraction of each side, the cloud and extrinsic
        moved with it (:func:`lccnet_jax.data.rig_change.change_rig`; before
        the colour jitter; 0: off).

    Returns:
      grain's ``DataLoaderIterator``: ``next`` -> batch dict, ``get_state()`` ->
      bytes, ``set_state(bytes)``.
    """
    if isinstance(source, Mapping):
        if split not in source:
            raise ConfigError(f"split {split!r} not in the source mapping (has {', '.join(map(str, source))})")
        source = source[split]
    name = f"{getattr(getattr(source, 'dataset_info', None), 'name', 'source')}/{split}"
    _check_dataset_args(batch_size=batch_size, num_points=num_points, shard_index=shard_index,
                        shard_count=shard_count, seed=seed, canvas_hw=canvas_hw)
    records = FrameRecords(source, name=name, allow_nonfinite=train)
    if len(records) == 0:
        raise DataError(f"{name}: the split has no record")
    if num_epochs is None and not train:
        num_epochs = 1
    stream_length = sys.maxsize if num_epochs is None else int(num_epochs) * len(records)
    stream = grain.IndexSampler(
        num_records=len(records), shuffle=train, seed=int(seed), num_epochs=num_epochs, shard_options=grain.NoSharding()
    )
    check_rig_change(max_rotation_deg=rig_rotation_deg, max_crop=rig_crop)
    prepare = PrepareExample(
        train=train, num_points=int(num_points), canvas_hw=tuple(canvas_hw), seed=int(seed), jitter=jitter, name=name,
        rig_rotation_deg=rig_rotation_deg, rig_crop=rig_crop,
    )
    batches = GlobalBatches(
        records, stream, stream_length=stream_length, prepare=prepare, batch_size=int(batch_size),
        shard_index=int(shard_index), shard_count=int(shard_count), drop_remainder=train,
    )
    if len(batches) == 0:
        raise ConfigError(
            f"{name}: {stream_length} examples make no full global batch of {int(batch_size) * int(shard_count)}"
        )
    loader = grain.DataLoader(
        data_source=batches,
        sampler=grain.SequentialSampler(num_records=len(batches)),
        worker_count=worker_count,
        worker_buffer_size=worker_buffer_size,
        shard_options=grain.NoSharding(),
        read_options=grain.ReadOptions(num_threads=read_threads, prefetch_buffer_size=read_threads),
    )
    return iter(loader)
