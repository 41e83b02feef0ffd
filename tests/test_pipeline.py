"""The grain input pipeline: batch contract, determinism, resume, sharding, bad records.

References: the records themselves (canvas, clouds, calibration must be copied
exactly), one shard with the global batch for N shards, plain-Python per-pixel formulas of torchvision's ColorJitter ops
(tolerance 1 grey level for rounding), numpy set logic for padding, cropping
and shard coverage, and an uninterrupted iterator for resume.
"""

from __future__ import annotations

import itertools
import json
import shutil

import numpy as np
import pytest

from lccnet_jax.data import batch as batch_lib
from lccnet_jax.data import pipeline
from lccnet_jax.data.kitti import KittiOdometry
from lccnet_jax.data.tfds_kitti import KittiOdometryBuilder, KittiOdometryConfig

CANVAS = (24, 40)
P = 64


class ArraySource:
    """An in-memory stand-in for a TFDS data source (records as the builders decode them)."""

    def __init__(self, n=10, *, seed=0, sizes=None, bad=None):
        rng = np.random.default_rng(seed)
        self.records = []
        for i in range(n):
            h, w = (20, 30) if i % 2 else (24, 40)
            n_points = sizes[i] if sizes is not None else int(rng.integers(20, 120))
            points = np.c_[np.arange(n_points), rng.normal(size=(n_points, 2))].astype(np.float32)
            self.records.append(
                {
                    "image": rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8),
                    "points_cam": points,
                    "reflectance": rng.random(n_points).astype(np.float32),
                    "K": np.array([[50.0 + i, 0, 20], [0, 50, 12], [0, 0, 1]]),
                    "T_cam_lidar": np.block([[np.eye(3), np.full((3, 1), 0.01 * i)], [np.zeros((1, 3)), np.ones((1, 1))]]),
                    "sequence": b"s",
                    "frame_id": f"{i:06d}".encode(),
                }
            )
        for i, change in (bad or {}).items():
            self.records[i].update(change)

    def __len__(self):
        return len(self.records)

    def __getitem__(self, i):
        return dict(self.records[i])


def _dataset(source, **overrides):
    options = dict(split="train", batch_size=2, num_points=P, seed=5, train=True, canvas_hw=CANVAS)
    options.update(overrides)
    return pipeline.make_dataset(source, **options)


def _take(it, k):
    return [next(it) for _ in range(k)]


def _assert_batches_equal(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for key in x:
            np.testing.assert_array_equal(x[key], y[key], err_msg=key)


# --------------------------------------------------------------------------
# Pure host transforms.


def test_fit_points_pads_in_order_with_mask():
    points = np.random.default_rng(0).normal(size=(10, 3)).astype(np.float32)
    out, valid = batch_lib.fit_points(points, None, num_points=16)
    assert out.shape == (16, 3) and out.dtype == np.float32 and valid.dtype == bool
    np.testing.assert_array_equal(out[:10], points)
    np.testing.assert_array_equal(out[10:], 0)
    np.testing.assert_array_equal(valid, np.arange(16) < 10)
    out, valid = batch_lib.fit_points(points, None, num_points=10)
    np.testing.assert_array_equal(out, points)
    assert valid.all()


def test_fit_points_crops_to_a_seeded_subset_in_scan_order():
    n = 1000
    points = np.c_[np.arange(n), np.zeros((n, 2))].astype(np.float32)  # x = original row
    out, valid = batch_lib.fit_points(points, np.random.default_rng(1), num_points=100)
    rows = out[:, 0].astype(int)
    assert valid.all() and len(set(rows)) == 100  # distinct input rows
    assert (np.diff(rows) > 0).all()  # original order kept
    np.testing.assert_array_equal(out, points[rows])
    again, _ = batch_lib.fit_points(points, np.random.default_rng(1), num_points=100)
    np.testing.assert_array_equal(out, again)
    other, _ = batch_lib.fit_points(points, np.random.default_rng(2), num_points=100)
    assert not np.array_equal(out, other)
    # uniform: each half of the scan gets about half of the kept points
    counts = [
        np.sum(batch_lib.fit_points(points, np.random.default_rng(s), num_points=100)[0][:, 0] < n / 2)
        for s in range(50)
    ]
    assert 45 < np.mean(counts) < 55


def test_place_on_canvas():
    image = np.random.default_rng(0).integers(1, 256, size=(5, 7, 3), dtype=np.uint8)
    canvas = batch_lib.place_on_canvas(image, canvas_hw=(8, 9))
    np.testing.assert_array_equal(canvas[:5, :7], image)
    assert not canvas[5:].any() and not canvas[:, 7:].any()
    with pytest.raises(ValueError, match="does not fit"):
        batch_lib.place_on_canvas(image, canvas_hw=(4, 9))


def _reference_jitter(image, order, factors):
    """torchvision's float ColorJitter ops, pixel by pixel in plain Python."""
    h, w, _ = image.shape
    x = [[[float(v) for v in image[i, j]] for j in range(w)] for i in range(h)]

    def grey(p):
        return 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2]

    def clip(v):
        return min(255.0, max(0.0, v))

    for name in order:
        f = factors[name]
        if name == "brightness":
            x = [[[clip(f * c) for c in p] for p in row] for row in x]
        elif name == "contrast":
            mean = sum(grey(p) for row in x for p in row) / (h * w)
            x = [[[clip(f * c + (1 - f) * mean) for c in p] for p in row] for row in x]
        else:
            x = [[[clip(f * c + (1 - f) * grey(p)) for c in p] for p in row] for row in x]
    return np.array(x)


@pytest.mark.parametrize("order", list(itertools.permutations(("brightness", "contrast", "saturation"))))
def test_color_jitter_matches_the_torchvision_formulas(order):
    rng = np.random.default_rng(len(order[0]))
    image = rng.integers(0, 256, size=(6, 7, 3), dtype=np.uint8)
    image[0, 0] = 255  # saturated pixels exercise the clipping
    image[0, 1] = 0
    factors = {"brightness": 1.09, "contrast": 0.91, "saturation": 1.1}
    got = pipeline.apply_color_jitter(image, order, factors)
    want = _reference_jitter(image, order, factors)
    assert got.dtype == np.uint8
    assert np.abs(got.astype(float) - want).max() <= 0.5 + 1e-3  # one rounding to nearest
    identity = pipeline.apply_color_jitter(image, order, {"brightness": 1.0, "contrast": 1.0, "saturation": 1.0})
    np.testing.assert_array_equal(identity, image)


def test_jitter_factors_in_range_and_random_order():
    orders = set()
    for s in range(200):
        order, factors = pipeline.jitter_factors(np.random.default_rng(s), brightness=0.1, contrast=0.1, saturation=0.1)
        orders.add(order)
        assert sorted(order) == ["brightness", "contrast", "saturation"]
        assert all(0.9 <= f <= 1.1 for f in factors.values())
    assert len(orders) == 6


# --------------------------------------------------------------------------
# The grain pipeline on an in-memory source.


def test_same_seed_same_batches_other_seed_differs():
    source = ArraySource()
    a = _take(_dataset(source), 6)
    b = _take(_dataset(source), 6)
    _assert_batches_equal(a, b)
    c = _take(_dataset(source, seed=6), 6)
    assert not all(np.array_equal(x["index"], y["index"]) for x, y in zip(a, c))
    assert not all(np.array_equal(x["image"], y["image"]) for x, y in zip(a, c))


def test_resume_from_state_repeats_the_uninterrupted_stream():
    source = ArraySource(n=7)
    uninterrupted = _take(_dataset(source), 9)
    it = _dataset(source)
    _take(it, 4)
    state = it.get_state()
    assert isinstance(state, bytes)
    json.loads(state)  # JSON, storable in a checkpoint
    fresh = _dataset(source)
    fresh.set_state(state)
    _assert_batches_equal(_take(fresh, 5), uninterrupted[4:])


# (n_a, n_b, share, k_a, k_b): k_b / k_a = share / (1 - share) * n_a / n_b rounded to whole repeats, by hand.
@pytest.mark.parametrize("n_a,n_b,share,k_a,k_b", [(154, 1600, 0.5, 10, 1), (10, 3, 0.25, 1, 1), (7, 7, 0.5, 1, 1),
                                                   (3, 40, 0.9, 1, 1), (100, 10, 0.5, 1, 10)])
def test_mixed_source_positions_and_share(n_a, n_b, share, k_a, k_b):
    """Positions are whole repeats of the first source, then of the second (a list built by hand)."""
    a, b = [("a", i) for i in range(n_a)], [("b", i) for i in range(n_b)]
    mixed = pipeline.MixedSource(a, b, share=share, name="a+b")
    assert [mixed[i] for i in range(len(mixed))] == a * k_a + b * k_b
    assert mixed.share == pytest.approx(k_b * n_b / (k_a * n_a + k_b * n_b))
    with pytest.raises(IndexError):
        mixed[len(mixed)]


def test_mixed_source_feeds_and_resumes_like_one_source():
    mixed = pipeline.MixedSource(ArraySource(n=5, seed=1), ArraySource(n=9, seed=2), share=0.5, name="first+second")
    uninterrupted = _take(_dataset(mixed), 8)
    it = _dataset(mixed)
    _take(it, 3)
    fresh = _dataset(mixed)
    fresh.set_state(it.get_state())
    _assert_batches_equal(_take(fresh, 5), uninterrupted[3:])
    with pytest.raises(ValueError, match="share must be in"):
        pipeline.MixedSource(ArraySource(n=5), ArraySource(n=5), share=1.0, name="x")


def test_train_batches_follow_the_contract_and_copy_the_records():
    source = ArraySource(sizes=[30, 100, 64, 65, 10, 200, 1, 64, 63, 90])
    seen = set()
    for batch in _take(_dataset(source, jitter=0.0), 10):
        assert batch["image"].shape == (2, *CANVAS, 3) and batch["image"].dtype == np.uint8
        assert batch["native_hw"].dtype == np.int32 and batch["index"].dtype == np.int64
        assert batch["points_cam"].shape == (2, P, 3) and batch["points_cam"].dtype == np.float32
        assert batch["valid"].shape == (2, P) and batch["valid"].dtype == bool
        assert batch["K"].dtype == np.float32 and batch["T_cam_lidar"].shape == (2, 4, 4)
        for b, index in enumerate(batch["index"]):
            record = source[int(index)]
            seen.add(int(index))
            h, w = record["image"].shape[:2]
            np.testing.assert_array_equal(batch["native_hw"][b], [h, w])
            np.testing.assert_array_equal(batch["image"][b, :h, :w], record["image"])  # jitter=0
            assert not batch["image"][b, h:].any() and not batch["image"][b, :, w:].any()
            n = record["points_cam"].shape[0]
            assert batch["valid"][b].sum() == min(n, P)
            if n <= P:
                np.testing.assert_array_equal(batch["points_cam"][b, :n], record["points_cam"])
                assert not batch["points_cam"][b, n:].any()
            else:
                rows = batch["points_cam"][b, :, 0].astype(int)
                np.testing.assert_array_equal(batch["points_cam"][b], record["points_cam"][rows])
                assert len(set(rows)) == P
            np.testing.assert_array_equal(batch["K"][b], record["K"].astype(np.float32))
            np.testing.assert_array_equal(batch["T_cam_lidar"][b], record["T_cam_lidar"].astype(np.float32))
    assert seen == set(range(10))


def test_random_batch_is_the_pipelines_batch_of_its_rows():
    """Reference: the evaluation pipeline over records cut from ``random_batch``'s rows (every key and dtype)."""
    from lccnet_jax.data.random_data import random_batch

    want = random_batch(np.random.default_rng(3), batch_size=3, num_points=P, canvas_hw=CANVAS, image_hw=(20, 30),
                        fill=0.7)
    records = [{"image": want["image"][b, :20, :30], "points_cam": want["points_cam"][b][want["valid"][b]],
                "K": want["K"][b].astype(np.float64), "T_cam_lidar": np.eye(4)} for b in range(3)]
    assert want["valid"].sum(axis=1).tolist() == [round(0.7 * P)] * 3 and not want["image"][:, 20:].any()
    (got,) = list(_dataset(records, train=False, batch_size=3))
    assert got.keys() == want.keys()
    for key in want:
        assert got[key].dtype == want[key].dtype, key
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)


def test_jitter_only_when_training_and_within_range():
    source = ArraySource(n=6)
    for batch in _take(_dataset(source, train=False, batch_size=3), 2):
        for b, index in enumerate(batch["index"]):
            h, w = source[int(index)]["image"].shape[:2]
            np.testing.assert_array_equal(batch["image"][b, :h, :w], source[int(index)]["image"])
    changed = 0
    grey = np.array([0.299, 0.587, 0.114])
    for batch in _take(_dataset(source, batch_size=3), 4):
        for b, index in enumerate(batch["index"]):
            original = source[int(index)]["image"]
            h, w = original.shape[:2]
            out = batch["image"][b, :h, :w]
            changed += not np.array_equal(out, original)
            assert not batch["image"][b, h:].any() and not batch["image"][b, :, w:].any()
            # contrast and saturation keep the mean grey level; brightness scales it by [0.9, 1.1]
            ratio = (out @ grey).mean() / (original @ grey).mean()
            assert 0.88 <= ratio <= 1.12
    assert changed == 12


def test_eval_is_one_ordered_pass_with_a_short_last_batch_and_fixed_crops():
    source = ArraySource(n=5, sizes=[200] * 5)
    batches = list(_dataset(source, train=False, batch_size=2))
    assert [len(b["index"]) for b in batches] == [2, 2, 1]
    np.testing.assert_array_equal(np.concatenate([b["index"] for b in batches]), np.arange(5))
    # the crop of a record depends on (seed, record index) only
    singles = list(_dataset(source, train=False, batch_size=1))
    np.testing.assert_array_equal(
        np.concatenate([b["points_cam"] for b in singles]), np.concatenate([b["points_cam"] for b in batches])
    )
    # training crops change from epoch to epoch
    train = _take(_dataset(source, batch_size=5), 2)
    order0, order1 = np.argsort(train[0]["index"]), np.argsort(train[1]["index"])
    assert not np.array_equal(train[0]["points_cam"][order0], train[1]["points_cam"][order1])


@pytest.mark.parametrize("train", [False, True])
def test_each_shard_takes_a_contiguous_block_of_every_global_batch(train):
    """Reference: one shard with the global batch (rows, jitter, crops bit-identical) and numpy set logic."""
    n, count, b = 10, 3, 2
    source = ArraySource(n=n, sizes=[200] * n)  # P = 64 < 200: every cloud is cropped by the example's RNG
    whole = list(_dataset(source, train=train, batch_size=count * b, num_epochs=2 if train else None))
    shards = [
        list(_dataset(source, train=train, batch_size=b, shard_index=s, shard_count=count, num_epochs=2 if train else None))
        for s in range(count)
    ]
    assert [len(s) for s in shards] == [len(whole)] * count  # the same number of steps on every process
    for k, batch in enumerate(whole):
        for s in range(count):
            for key in batch:
                np.testing.assert_array_equal(shards[s][k][key], batch[key][s * b : (s + 1) * b], err_msg=key)
    if train:  # 2 epochs of 10 records: 3 global batches of 6 (the last 2 dropped)
        assert len(whole) == 3 and all(len(x["index"]) == 6 for x in whole)
        assert sorted(np.concatenate([x["index"] for x in whole])[:n]) == list(range(n))  # epoch 1: each once
    else:  # one ordered pass; shard 2's block of the last batch (records 10, 11) is empty
        np.testing.assert_array_equal(np.concatenate([x["index"] for x in whole]), np.arange(n))
        assert [len(s[-1]["index"]) for s in shards] == [2, 2, 0]
        assert shards[2][-1]["image"].shape == (0, *CANVAS, 3)


def test_one_shards_state_resumes_every_shard_and_another_topology():
    """Reference: the uninterrupted iterators; the state counts global batches and names no shard."""
    source = ArraySource(n=7)
    whole = _take(_dataset(source, batch_size=4), 6)
    shards = [_dataset(source, batch_size=2, shard_index=s, shard_count=2) for s in range(2)]
    for it in shards:
        _take(it, 2)
    state = shards[0].get_state()
    assert state == shards[1].get_state()
    for s in range(2):  # shard 0's state (the one a checkpoint stores) resumes shard 1 as well
        fresh = _dataset(source, batch_size=2, shard_index=s, shard_count=2)
        fresh.set_state(state)
        _assert_batches_equal(_take(fresh, 4), [{k: v[2 * s : 2 * s + 2] for k, v in x.items()} for x in whole[2:]])
    one = _dataset(source, batch_size=4)  # two processes -> one, same global batch
    one.set_state(state)
    _assert_batches_equal(_take(one, 4), whole[2:])


def test_batches_do_not_depend_on_the_worker_count():
    source = ArraySource(n=7)
    in_process = _take(_dataset(source, batch_size=3), 5)
    workers = _dataset(source, batch_size=3, worker_count=2)
    _assert_batches_equal(_take(workers, 5), in_process)
    assert json.loads(workers.get_state())["worker_count"] == 2


@pytest.mark.parametrize(
    "change, message",
    [
        ({"points_cam": np.zeros((0, 3), np.float32)}, "record 3: empty point cloud"),
        ({"points_cam": np.full((5, 3), np.nan, np.float32)}, "record 3: points_cam has NaN"),
        ({"points_cam": np.zeros((5, 3), np.float64)}, "record 3: points_cam must be"),
        ({"image": np.zeros((30, 40, 3), np.uint8)}, "record 3: image of 30x40 does not fit"),
        ({"image": np.zeros((20, 30), np.uint8)}, "record 3: image must be"),
        ({"K": np.eye(4)}, "record 3: K must be"),
    ],
)
def test_bad_records_raise_with_their_index(change, message):
    source = ArraySource(n=6, bad={3: change})
    with pytest.raises(ValueError, match=message):
        list(_dataset(source, train=False, batch_size=2))


def test_bad_arguments():
    source = ArraySource(n=4)
    with pytest.raises(ValueError, match="shard_index"):
        _dataset(source, shard_index=2, shard_count=2)
    with pytest.raises(ValueError, match="batch_size"):
        _dataset(source, batch_size=0)
    with pytest.raises(ValueError, match="seed"):
        _dataset(source, seed=-1)
    with pytest.raises(ValueError, match="no full global batch of 6"):
        _dataset(source, batch_size=3, shard_count=2, num_epochs=1)
    with pytest.raises(ValueError, match="split 'validation' not in"):
        _dataset({"train": source}, split="validation")


# --------------------------------------------------------------------------
# On the KITTI sample through TFDS.


@pytest.fixture(scope="module")
def kitti_data(kitti_dir, tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("pipeline_tfds")
    config = KittiOdometryConfig(name="pipe_seq90", train_sequences=("90",), validation_sequences=(), test_sequences=())
    source = pipeline.open_source(
        "kitti_odometry", data_dir=data_dir, config=config, split="train", manual_dir=kitti_dir / "odometry"
    )
    return data_dir, config, source


def test_kitti_batch_contract(kitti_data, kitti_dir):
    _, _, source = kitti_data
    it = pipeline.make_dataset(source, split="train", batch_size=3, num_points=131072, seed=0, train=False)
    batch = next(it)
    assert batch["image"].shape == (3, 384, 1280, 3) and batch["points_cam"].shape == (3, 131072, 3)
    frames = KittiOdometry(kitti_dir / "odometry", "90")
    for b, index in enumerate(batch["index"]):
        frame = frames[int(index)]
        np.testing.assert_array_equal(batch["image"][b, :375, :1242], frame.image)
        assert not batch["image"][b, 375:].any() and not batch["image"][b, :, 1242:].any()
        np.testing.assert_array_equal(batch["native_hw"][b], frame.image_hw)
        n = frame.points_cam.shape[0]
        np.testing.assert_array_equal(batch["points_cam"][b, :n], frame.points_cam)
        assert batch["valid"][b].sum() == n
        np.testing.assert_array_equal(batch["K"][b], frame.K.astype(np.float32))
        np.testing.assert_array_equal(batch["T_cam_lidar"][b], frame.T_cam_lidar.astype(np.float32))


def test_corrupt_and_missing_record_files(kitti_data, tmp_path):
    data_dir, config, _ = kitti_data
    copy = tmp_path / "copy"
    shutil.copytree(data_dir, copy)
    builder = KittiOdometryBuilder(data_dir=str(copy), config=config, file_format="array_record")
    (record_file,) = builder.data_path.glob("*.array_record-*")
    data = bytearray(record_file.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 4096] = bytes(4096)  # zero a 4 KiB block in the middle
    record_file.write_bytes(bytes(data))
    records = pipeline.FrameRecords(builder.as_data_source("train"), name="kitti_odometry/train")
    failures = []
    for i in range(len(records)):
        try:
            records[i]
        except ValueError as err:
            failures.append(str(err))
    assert failures and all("cannot be read or decoded" in f and "kitti_odometry/train: record" in f for f in failures)
    assert all(f"({record_file}, record " in f and "\n" not in f for f in failures)  # the shard file, on one line
    # The evaluation's wrappers (image replaced, camera turned) keep the dataset's name and its shard layout.
    from lccnet_jax.data.image_source import ImageSource
    from lccnet_jax.data.rig_change import RotatedRigs

    wrapped = ImageSource(RotatedRigs(builder.as_data_source("train"), max_rotation_deg=1.0), "blank")
    with pytest.raises(ValueError, match=r"kitti_odometry/train: record \d+ \(.*array_record.*, record \d+ of it\)"):
        for _ in pipeline.make_dataset(wrapped, split="train", batch_size=1, num_points=8, seed=0, train=False,
                                       read_threads=1):
            pass

    record_file.unlink()
    with pytest.raises(FileNotFoundError, match="record files missing"):
        pipeline.open_source("kitti_odometry", data_dir=copy, config=config, split="train")
