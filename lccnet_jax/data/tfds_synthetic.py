"""TFDS builder ``lccnet_synthetic``: the procedural street scenes as records.

Host code: TFDS around the jitted synthetic renderer.

Each record is the :class:`~lccnet_jax.data.record.Frame` of
:func:`lccnet_jax.data.synthetic.synthetic_frame` for one seed, stored with the
features of ``kitti_odometry`` (:func:`lccnet_jax.data.tfds_kitti.frame_features`),
so the pipeline reads both the same way. ``sequence`` is ``"synthetic"`` and
``frame_id`` the seed. No TensorFlow needed (``array_record``, the default
file format, read with ``builder.as_data_source(split)``); nothing is
downloaded. Importing this module registers the name, so
``tfds.builder("lccnet_synthetic/tiny", data_dir=...).download_and_prepare()``
builds as it is.

Seeds are fixed per split and the ranges are disjoint: record ``i`` of a split
is scene ``SPLIT_SEED_OFFSETS[split] + i`` (train from 0, validation from
1,000,000, test from 2,000,000; at most 1,000,000 scenes per split). Records
keep seed order (``disable_shuffling``).

Configs (:class:`SyntheticBuilderConfig`):

- ``default``: KITTI size 1242x375, full 64-beam LiDAR, 2000 / 200 / 200 scenes.
- ``cpu``: the same sensors, 400 / 50 / 50 scenes (a CPU-sized run).
- ``randomized``: KITTI size, the HDL-64E beam layout, and per-scene sensor
  poses (:data:`RANDOMIZED_SENSORS`: the camera's mount on the LiDAR, the
  LiDAR's height, attitude and heading in the street), 2000 / 200 / 200.
  With a fixed rig and a fixed sensor height the depth image of a
  decalibrated cloud gives the decalibration away without the camera
  (docs/RESULTS.md, "Does the network need the camera?"); here it cannot.
- ``cpu_randomized``: the same, 1600 / 50 / 50.
- ``varied`` / ``cpu_varied``: the randomized sensors in more kinds of
  street (:data:`VARIED_SCENES`): a third of the facades are hedges or tree
  lines, and a third of the scenes are open roads between vegetation and
  grass verges; 2000 / 200 / 200 and 1600 / 50 / 50.
- ``cpu_wide_rigs``: ``cpu_varied`` with camera mounts +-1.2 m / +-12 deg
  about KITTI's and LiDAR heights 1.23-2.23 m (:data:`WIDE_RIGS`), 1600 / 50 / 50.
- ``tiny``: 64x208 image, 16 beams at 0.64 deg, 8 / 4 / 4 scenes (tests).

A scene whose cloud is empty after the ego-box filter is skipped, logged and
listed in ``builder.info.metadata["skipped_frames"]``; the number of records
per split is in ``info.splits``.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator

import tensorflow_datasets as tfds

from lccnet_jax.data.synthetic import KITTI_IMAGE_HW, SyntheticConfig, synthetic_frame
from lccnet_jax.data.tfds_kitti import frame_features, frame_to_example
from lccnet_jax.data.tfds_writer import StreamingSplitsMixin
from lccnet_jax.errors import ConfigError

_log = logging.getLogger(__name__)

SPLIT_SEED_OFFSETS = {"train": 0, "validation": 1_000_000, "test": 2_000_000}
# Sensor fields of the randomized configs (SyntheticConfig's names and units).
RANDOMIZED_SENSORS = dict(
    beam_layout="hdl64e", lidar_height_spread_m=0.3, ego_tilt_deg=3.0, ego_yaw_deg=15.0,
    rig_translation_m=0.5, rig_rotation_deg=8.0,
)
# Scene fields of the varied configs, on top of the randomized sensors.
VARIED_SCENES = dict(RANDOMIZED_SENSORS, vegetation=0.35, open_road=0.3)
# Wider mounts and sensor heights: the depth image alone cannot place the camera within range 1's +-1.5 m.
WIDE_RIGS = dict(VARIED_SCENES, rig_translation_m=1.2, rig_rotation_deg=12.0, lidar_height_spread_m=0.5)
_SENSOR_FIELDS = ("beam_layout", "lidar_height_spread_m", "ego_tilt_deg", "ego_yaw_deg", "rig_translation_m",
                  "rig_rotation_deg", "vegetation", "open_road")
MAX_SCENES_PER_SPLIT = 1_000_000


@dataclasses.dataclass(eq=False)
class SyntheticBuilderConfig(tfds.core.BuilderConfig):
    """Sensor options and scene counts of one ``lccnet_synthetic`` config.

    Attributes:
      image_hw: image ``(height, width)`` in pixels.
      num_beams: LiDAR beams.
      azimuth_step_deg: LiDAR horizontal step, degrees.
      beam_layout, lidar_height_spread_m, ego_tilt_deg, ego_yaw_deg,
        rig_translation_m, rig_rotation_deg, vegetation, open_road: the
        per-scene draws (:class:`~lccnet_jax.data.synthetic.SyntheticConfig`'s fields).
      num_train: scenes in the train split.
      num_validation: scenes in the validation split.
      num_test: scenes in the test split.
    """

    image_hw: tuple[int, int] = KITTI_IMAGE_HW
    num_beams: int = SyntheticConfig.num_beams  # the generator's defaults: one place to change them
    azimuth_step_deg: float = SyntheticConfig.azimuth_step_deg
    beam_layout: str = SyntheticConfig.beam_layout
    lidar_height_spread_m: float = SyntheticConfig.lidar_height_spread_m
    ego_tilt_deg: float = SyntheticConfig.ego_tilt_deg
    ego_yaw_deg: float = SyntheticConfig.ego_yaw_deg
    rig_translation_m: float = SyntheticConfig.rig_translation_m
    rig_rotation_deg: float = SyntheticConfig.rig_rotation_deg
    vegetation: float = SyntheticConfig.vegetation
    open_road: float = SyntheticConfig.open_road
    num_train: int = 2000
    num_validation: int = 200
    num_test: int = 200

    def __post_init__(self):
        self.image_hw = tuple(int(v) for v in self.image_hw)
        for field in ("num_train", "num_validation", "num_test"):
            n = getattr(self, field)
            if not (isinstance(n, int) and 0 <= n <= MAX_SCENES_PER_SPLIT):
                raise ConfigError(
                    f"SyntheticBuilderConfig.{field} must be an int in [0, {MAX_SCENES_PER_SPLIT}], got {n!r}"
                )
        if not self.splits:
            raise ConfigError(f"SyntheticBuilderConfig {self.name!r}: every split is empty")
        self.synthetic_config()  # validates the sensor options

    def synthetic_config(self) -> SyntheticConfig:
        """The generator options of this config."""
        return SyntheticConfig(image_hw=self.image_hw, num_beams=self.num_beams, azimuth_step_deg=self.azimuth_step_deg,
                               **{field: getattr(self, field) for field in _SENSOR_FIELDS})

    @property
    def splits(self) -> dict[str, int]:
        """``{split: number of scenes}`` for the non-empty splits."""
        counts = {"train": self.num_train, "validation": self.num_validation, "test": self.num_test}
        return {split: n for split, n in counts.items() if n}

    def content(self) -> dict:
        """The fields that determine the records (stored in the dataset's metadata)."""
        return {
            "image_hw": list(self.image_hw),
            "num_beams": self.num_beams,
            "azimuth_step_deg": self.azimuth_step_deg,
            # Scene-variation fields only where they differ from the generator's
            # defaults: records built before a field existed keep matching.
            **{field: getattr(self, field) for field in _SENSOR_FIELDS
               if getattr(self, field) != getattr(SyntheticConfig, field)},
            "splits": self.splits,
            "seed_offsets": {split: SPLIT_SEED_OFFSETS[split] for split in self.splits},
        }


def split_seeds(split: str, n: int) -> range:
    """The scene seeds of the first ``n`` records of ``split``."""
    if split not in SPLIT_SEED_OFFSETS:
        raise ConfigError(f"unknown split {split!r}; splits: {', '.join(SPLIT_SEED_OFFSETS)}")
    offset = SPLIT_SEED_OFFSETS[split]
    return range(offset, offset + n)


class LccnetSyntheticBuilder(StreamingSplitsMixin, tfds.core.GeneratorBasedBuilder):
    """Procedural street scenes seen by a KITTI-like camera and LiDAR."""

    name = "lccnet_synthetic"
    VERSION = tfds.core.Version("1.2.0")
    RELEASE_NOTES = {
        "1.0.0": "First release.",
        "1.1.0": "Renderer: cast shadows, optics blur, triangular sensor noise at the configured level, "
        "LiDAR dropouts and retro-reflective intensities; faster on CPU.",
        "1.2.0": "Configs randomized and cpu_randomized (per-scene camera mount and LiDAR pose, HDL-64E beams), "
        "varied and cpu_varied (also vegetation and open roads), cpu_wide_rigs; the other configs' records are unchanged.",
    }
    BUILDER_CONFIGS = [
        SyntheticBuilderConfig(name="default", description="KITTI-size scenes, 2000 / 200 / 200"),
        SyntheticBuilderConfig(
            name="cpu", description="KITTI-size scenes, 400 / 50 / 50", num_train=400, num_validation=50, num_test=50
        ),
        SyntheticBuilderConfig(
            name="randomized", description="KITTI-size scenes, per-scene sensor poses, 2000 / 200 / 200",
            **RANDOMIZED_SENSORS,
        ),
        SyntheticBuilderConfig(
            name="cpu_randomized", description="KITTI-size scenes, per-scene sensor poses, 1600 / 50 / 50",
            num_train=1600, num_validation=50, num_test=50, **RANDOMIZED_SENSORS,
        ),
        SyntheticBuilderConfig(
            name="varied", description="KITTI-size scenes, per-scene sensor poses, vegetation, open roads, "
            "2000 / 200 / 200", **VARIED_SCENES,
        ),
        SyntheticBuilderConfig(
            name="cpu_varied", description="KITTI-size scenes, per-scene sensor poses, vegetation, open roads, "
            "1600 / 50 / 50", num_train=1600, num_validation=50, num_test=50, **VARIED_SCENES,
        ),
        SyntheticBuilderConfig(
            name="cpu_wide_rigs", description="KITTI-size scenes, wider camera mounts and LiDAR heights, vegetation, "
            "open roads, 1600 / 50 / 50", num_train=1600, num_validation=50, num_test=50, **WIDE_RIGS,
        ),
        SyntheticBuilderConfig(
            name="tiny",
            description="64x208 image, 16-beam LiDAR, 8 / 4 / 4 scenes (tests)",
            image_hw=(64, 208),
            num_beams=16,
            azimuth_step_deg=0.64,
            num_train=8,
            num_validation=4,
            num_test=4,
        ),
    ]
    DEFAULT_CONFIG_NAME = "default"

    def _info(self) -> tfds.core.DatasetInfo:
        return self.dataset_info_from_configs(
            description="Procedural street scenes (camera image, LiDAR cloud in the camera frame, K, T_cam_lidar).",
            features=frame_features(),
            disable_shuffling=True,
            metadata=tfds.core.MetadataDict(),
        )

    def _split_generators(self, dl_manager: tfds.download.DownloadManager):
        del dl_manager  # nothing to download
        config: SyntheticBuilderConfig = self.builder_config
        self.info.metadata["config"] = config.content()
        self.info.metadata["skipped_frames"] = {split: [] for split in config.splits}
        return {split: self._generate_examples(split, n) for split, n in config.splits.items()}

    def _generate_examples(self, split: str, n: int) -> Iterator[tuple[str, dict]]:
        generator_config = self.builder_config.synthetic_config()
        skipped = self.info.metadata["skipped_frames"][split]
        for seed in split_seeds(split, n):
            try:
                frame = synthetic_frame(seed, config=generator_config)
            except ValueError as err:
                if "ego box" not in str(err):
                    raise
                _log.warning("lccnet_synthetic %s: skipping scene %d: %s", split, seed, err)
                skipped.append({"sequence": "synthetic", "frame_id": str(seed), "reason": str(err)})
                continue
            yield f"{seed:010d}", frame_to_example(frame)
        if skipped:
            _log.warning(
                "lccnet_synthetic %s: skipped %d scenes (see info.metadata['skipped_frames'])", split, len(skipped)
            )
