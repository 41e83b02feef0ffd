"""The exact rig changes of :mod:`lccnet_jax.data.rig_change` and their place in the input pipeline.

References: scipy's ``Rotation.from_euler("xyz")`` for the angle convention; a
numpy bilinear sampler written here for the warped image; the pinhole
projection done by hand in float64 for the consistency of image, cloud and
intrinsics. Tolerances: 2 grey levels on a smooth image (OpenCV's bilinear
weights are quantised to 1/32 pixel), 1e-5 m for points, exact for crops.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lccnet_jax.data import pipeline
from lccnet_jax.data.rig_change import change_rig, crop_image, rotate_camera, rotation_from_euler_deg
from lccnet_jax.errors import ConfigError

K_KITTI = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
HW = (375, 1242)


def _smooth_image(h=HW[0], w=HW[1]) -> np.ndarray:
    """A smooth RGB pattern (every channel varies slowly), so bilinear sampling is well defined to a grey level."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    channels = [
        127.5 + 100 * np.sin(x / 37.0) * np.cos(y / 23.0),
        127.5 + 110 * np.sin(x / 51.0 + y / 41.0),
        127.5 + 90 * np.cos(x / 29.0 - y / 61.0),
    ]
    return np.clip(np.stack(channels, -1), 0, 255).round().astype(np.uint8)


def _bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Pixel-centre bilinear sample of ``image`` at ``(u, v)`` (x, y in pixels), numpy only."""
    x0, y0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fx, fy = (u - x0)[:, None], (v - y0)[:, None]
    img = image.astype(np.float64)
    return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1]
            + (1 - fx) * fy * img[y0 + 1, x0] + fx * fy * img[y0 + 1, x0 + 1])


def _project(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = points.astype(np.float64) @ K.T
    return p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]


@pytest.mark.parametrize("angles", [(0.0, 0.0, 0.0), (3.0, -2.0, 4.5), (-5.0, 5.0, -5.0), (10.0, 0.0, -7.0)])
def test_euler_convention_is_scipys_xyz(angles):
    np.testing.assert_allclose(rotation_from_euler_deg(angles), Rotation.from_euler("xyz", angles, degrees=True).as_matrix(),
                               rtol=0, atol=1e-6)


def _cloud(rng, n=4000) -> np.ndarray:
    """Points in front of the camera whose pixels land well inside the image before and after a few degrees."""
    z = rng.uniform(5.0, 40.0, n)
    u = rng.uniform(200, HW[1] - 200, n)
    v = rng.uniform(90, HW[0] - 90, n)
    x = (u - K_KITTI[0, 2]) * z / K_KITTI[0, 0]
    y = (v - K_KITTI[1, 2]) * z / K_KITTI[1, 1]
    return np.stack([x, y, z], -1).astype(np.float32)


@pytest.mark.parametrize("angles", [(3.0, -2.0, 4.5), (-5.0, 5.0, -5.0)])
def test_rotated_camera_sees_each_point_where_the_old_one_did(angles):
    """The warped image at a point's new pixel (R p through K) equals the old image at its old pixel, and the new
    extrinsic maps the LiDAR points onto the moved cloud."""
    rng = np.random.default_rng(0)
    image = _smooth_image()
    points = _cloud(rng)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [1.0, -2.0, 0.5], degrees=True).as_matrix()
    T[:3, 3] = [0.06, -0.08, -0.27]
    R = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
    warped, points_new, T_new = rotate_camera(image, points, K_KITTI, T, R)
    assert warped.shape == image.shape and warped.dtype == np.uint8
    np.testing.assert_allclose(points_new, points.astype(np.float64) @ R.T, rtol=0, atol=1e-5)
    points_lidar = (points.astype(np.float64) - T[:3, 3]) @ T[:3, :3]  # inv(T) p, by hand
    np.testing.assert_allclose(points_lidar @ T_new[:3, :3].T + T_new[:3, 3], points_new, rtol=0, atol=1e-5)
    u0, v0 = _project(points, K_KITTI)
    u1, v1 = _project(points_new, K_KITTI)
    inside = (u1 > 1) & (u1 < HW[1] - 2) & (v1 > 1) & (v1 < HW[0] - 2)
    assert inside.mean() > 0.9
    old = _bilinear(image, u0[inside], v0[inside])
    new = _bilinear(warped, u1[inside], v1[inside])
    assert np.abs(new - old).max() <= 4.0 and np.abs(new - old).mean() < 1.0


def test_uncovered_pixels_are_reflected_not_black():
    """At 5 deg per axis a constant border would blacken over 5 % of the image; reflection adds no black pixel."""
    import cv2

    from lccnet_jax.data.rig_change import rotation_homography

    image = _smooth_image()
    R = rotation_from_euler_deg([5.0, 5.0, 5.0])
    warped, _, _ = rotate_camera(image, _cloud(np.random.default_rng(1), 10), K_KITTI, np.eye(4), R)
    black = lambda im: (im == 0).all(axis=-1).mean()  # noqa: E731
    constant = cv2.warpPerspective(image, rotation_homography(K_KITTI, R), HW[::-1], borderMode=cv2.BORDER_CONSTANT)
    assert black(constant) > 0.05
    assert black(warped) <= black(image) + 1e-3


def test_crop_moves_the_principal_point_exactly():
    rng = np.random.default_rng(2)
    image = _smooth_image()
    points = _cloud(rng)
    window, K_window = crop_image(image, K_KITTI, x0=37, y0=11, width=1100, height=330)
    assert window.shape == (330, 1100, 3)
    u0, v0 = _project(points, K_KITTI)
    u1, v1 = _project(points, K_window)
    np.testing.assert_allclose(u1, u0 - 37, rtol=0, atol=1e-9)
    np.testing.assert_allclose(v1, v0 - 11, rtol=0, atol=1e-9)
    iu, iv = np.round(u1).astype(int), np.round(v1).astype(int)
    keep = (iu >= 0) & (iu < 1100) & (iv >= 0) & (iv < 330)
    np.testing.assert_array_equal(window[iv[keep], iu[keep]], image[iv[keep] + 11, iu[keep] + 37])
    with pytest.raises(ValueError, match="does not fit a 1242x375 image"):
        crop_image(image, K_KITTI, x0=200, y0=0, width=1100, height=330)


def test_change_rig_draws_within_its_ranges_and_is_seeded():
    image, points = _smooth_image(), _cloud(np.random.default_rng(3), 50)
    T = np.eye(4)
    out = [change_rig(image, points, K_KITTI, T, np.random.default_rng(7), max_rotation_deg=5.0, max_crop=0.1)
           for _ in range(2)]
    for a, b in zip(*out):
        np.testing.assert_array_equal(a, b)
    for seed in range(20):
        img, pts, K, T_new = change_rig(image, points, K_KITTI, T, np.random.default_rng(seed), max_rotation_deg=5.0,
                                        max_crop=0.1)
        angles = Rotation.from_matrix(T_new[:3, :3]).as_euler("xyz", degrees=True)
        assert np.all(np.abs(angles) <= 5.0 + 1e-4) and np.allclose(T_new[:3, 3], 0)
        assert 0.9 * HW[0] - 1 <= img.shape[0] <= HW[0] and 0.9 * HW[1] - 1 <= img.shape[1] <= HW[1]
        dx, dy = K_KITTI[0, 2] - K[0, 2], K_KITTI[1, 2] - K[1, 2]
        assert 0 <= dx <= HW[1] - img.shape[1] and 0 <= dy <= HW[0] - img.shape[0]
    same = change_rig(image, points, K_KITTI, T, np.random.default_rng(0), max_rotation_deg=0.0, max_crop=0.0)
    assert same[0] is image and same[1] is points and same[2] is K_KITTI
    for kwargs, match in (({"max_rotation_deg": -1.0, "max_crop": 0.0}, "rig rotation"),
                          ({"max_rotation_deg": 0.0, "max_crop": 0.5}, "rig crop")):
        with pytest.raises(ConfigError, match=match):
            change_rig(image, points, K_KITTI, T, np.random.default_rng(0), **kwargs)


class _Frames:
    """Two KITTI-size records: a smooth image, a cloud in front of the camera."""

    def __init__(self):
        rng = np.random.default_rng(4)
        self.records = [{"image": _smooth_image(), "points_cam": _cloud(rng, 300), "K": K_KITTI, "T_cam_lidar": np.eye(4),
                         "sequence": b"s", "frame_id": f"{i:06d}".encode()} for i in range(2)]

    def __len__(self):
        return 2

    def __getitem__(self, i):
        return dict(self.records[i])


def test_pipeline_changes_each_training_rig_consistently_and_never_evaluation():
    """Train batches: each row's extrinsic is a pure rotation of the record's, its cloud that rotation of the
    record's, its principal point moved by a crop; evaluation batches are the records as stored."""
    source = _Frames()
    opts = dict(split="train", batch_size=2, num_points=300, seed=0, canvas_hw=(384, 1280), jitter=0.0,
                rig_rotation_deg=5.0, rig_crop=0.1)
    batch = next(pipeline.make_dataset(source, train=True, **opts))
    for row in range(2):
        rec = source.records[int(batch["index"][row])]
        R = batch["T_cam_lidar"][row][:3, :3].astype(np.float64)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
        assert 0.5 < Rotation.from_matrix(R).magnitude() * 180 / np.pi <= 5.0 * np.sqrt(3) + 1e-3
        np.testing.assert_allclose(batch["points_cam"][row], rec["points_cam"] @ R.T, rtol=0, atol=1e-4)
        assert tuple(batch["native_hw"][row]) != HW
    evaluated = next(pipeline.make_dataset(source, train=False, **opts))
    np.testing.assert_array_equal(evaluated["points_cam"][0], source.records[0]["points_cam"])
    np.testing.assert_array_equal(evaluated["image"][0, : HW[0], : HW[1]], source.records[0]["image"])
    with pytest.raises(ConfigError, match="rig crop"):
        pipeline.make_dataset(source, train=True, **{**opts, "rig_crop": 0.7})


def test_rotated_rigs_give_each_record_a_fixed_rotation_within_range():
    """Records (dicts and Frames) keep K and their LiDAR points, and their camera frame moves by the record's own
    rotation: the same on every read, different between records, within the range (scipy's Euler angles)."""
    from lccnet_jax.data.record import Frame
    from lccnet_jax.data.rig_change import RotatedRigs

    source = _Frames()
    rigs = RotatedRigs(source, max_rotation_deg=5.0, seed=3)
    rotations = [rigs.rotation(i) for i in range(2)]
    assert not np.allclose(rotations[0], rotations[1])
    for i in range(2):
        R = Rotation.from_matrix(rotations[i]).as_euler("xyz", degrees=True)
        assert np.all(np.abs(R) <= 5.0 + 1e-4)
        rec, got = source.records[i], rigs[i]
        np.testing.assert_allclose(got["T_cam_lidar"][:3, :3], rotations[i], atol=1e-12)
        np.testing.assert_allclose(got["points_cam"], rec["points_cam"] @ rotations[i].T, rtol=0, atol=1e-4)
        np.testing.assert_array_equal(got["K"], rec["K"])
        np.testing.assert_array_equal(rigs[i]["image"], got["image"])
    r = source.records[0]
    frame = Frame(image=r["image"], points_lidar=r["points_cam"], reflectance=np.zeros(len(r["points_cam"]), np.float32),
                  points_cam=r["points_cam"], K=r["K"], T_cam_lidar=r["T_cam_lidar"], sequence="s", frame_id="0")
    moved = RotatedRigs([frame], max_rotation_deg=5.0, seed=3)[0]
    np.testing.assert_array_equal(moved.points_lidar, frame.points_lidar)
    np.testing.assert_allclose(moved.points_cam, rigs[0]["points_cam"], atol=1e-6)
    np.testing.assert_array_equal(moved.image, rigs[0]["image"])
