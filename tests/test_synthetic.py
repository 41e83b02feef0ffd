"""The synthetic street-scene generator and the edge-alignment score.

References, none of them the generator's own code path:
- calibration: the data folder's ``odometry/sequences/90/calib.txt`` split by hand;
- geometry: a float64 numpy ray caster written here with different
  algorithms (box faces one plane at a time instead of slabs, quadratics
  solved in float64, cylinder bottom caps included), and implicit surface
  equations for every LiDAR point;
- camera/LiDAR agreement: points re-projected here with ``K`` and
  ``T_cam_lidar`` (numpy) against the rendered primitive-id image;
- edge score: scipy.ndimage Sobel / maximum filters and explicit pixel
  floors, at the silhouette points of ``align.lidar_edge_points`` (tested
  on hand-built scans in tests/test_align.py).
Most tests use a 125x414 image (K scaled); one determinism/contract test and
the alignment tests run at the full 375x1242.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial.transform import Rotation

from lccnet_jax.align import edge_alignment_score, lidar_edge_points
from lccnet_jax.geometry import NEAR_PLANE_M
from lccnet_jax.data.synthetic import (
    CATEGORY_NAMES,
    KITTI_K,
    KITTI_T_CAM2_VELO,
    SyntheticConfig,
    category_of_id,
    jitted_renderer,
    small_config,
    synthetic_frame,
    synthetic_frame_and_labels,
)
from lccnet_jax.data.synthetic import scene as S
from lccnet_jax.data.tfds_synthetic import RANDOMIZED_SENSORS

SMALL = small_config()
FULL = SyntheticConfig()
T_MIN = 1e-3


@pytest.fixture(scope="module")
def small_frames():
    return [synthetic_frame_and_labels(seed, config=SMALL) for seed in range(6)]


RANDOMIZED = small_config(**RANDOMIZED_SENSORS, vegetation=0.5, open_road=0.3)


@pytest.fixture(scope="module")
def randomized_frames():
    return [synthetic_frame_and_labels(seed, config=RANDOMIZED) for seed in range(4)]


@pytest.fixture(scope="module")
def full_frames():
    return [synthetic_frame(seed, config=FULL) for seed in range(6)]


def _rotated(T: np.ndarray, axis: int, degrees: float) -> np.ndarray:
    """``R @ T``: the extrinsic rotated about a camera axis."""
    R = np.eye(4)
    R[:3, :3] = Rotation.from_rotvec(np.eye(3)[axis] * np.radians(degrees)).as_matrix()
    return R @ T


# --------------------------------------------------------------------------- reference ray caster


def _reference_cast(scene, origin, dirs):
    """Nearest hit per ray in float64: ``(t, id)``; id 0 / t inf for none."""
    geom = np.asarray(scene.geom, np.float64)
    active = np.asarray(scene.active)
    o = np.asarray(origin, np.float64)
    d = np.asarray(dirs, np.float64)
    n = d.shape[0]
    best_t = np.full(n, np.inf)
    best_id = np.zeros(n, np.int64)

    def offer(t, ok, pid):
        t = np.where(ok & (t > T_MIN), t, np.inf)
        closer = t < best_t
        best_t[closer] = t[closer]
        best_id[closer] = pid

    with np.errstate(divide="ignore", invalid="ignore"):
        offer(-o[2] / d[:, 2], d[:, 2] < 0, 1)
        for row in range(S.BOX_START, S.CYL_START):
            if not active[row]:
                continue
            lo, hi = geom[row, :3], geom[row, 3:]
            for axis in range(3):
                others = [a for a in range(3) if a != axis]
                for plane in (lo[axis], hi[axis]):
                    t = (plane - o[axis]) / d[:, axis]
                    q = o + t[:, None] * d
                    inside = np.all([(q[:, a] >= lo[a] - 1e-7) & (q[:, a] <= hi[a] + 1e-7) for a in others], axis=0)
                    offer(t, inside, row + 1)
        for row in range(S.CYL_START, S.ELL_START):
            if not active[row]:
                continue
            cx, cy, r, z0, z1 = geom[row, :5]
            ox, oy = o[0] - cx, o[1] - cy
            a = d[:, 0] ** 2 + d[:, 1] ** 2
            b = 2 * (ox * d[:, 0] + oy * d[:, 1])
            c = ox**2 + oy**2 - r**2
            disc = b * b - 4 * a * c
            for sign in (-1.0, 1.0):
                t = (-b + sign * np.sqrt(np.maximum(disc, 0))) / (2 * a)
                z = o[2] + t * d[:, 2]
                offer(t, (disc >= 0) & (z >= z0) & (z <= z1), row + 1)
            for cap in (z0, z1):
                t = (cap - o[2]) / d[:, 2]
                q = o + t[:, None] * d
                offer(t, (q[:, 0] - cx) ** 2 + (q[:, 1] - cy) ** 2 <= r * r, row + 1)
        for row in range(S.ELL_START, S.N_PRIMITIVES):
            if not active[row]:
                continue
            c0, radii = geom[row, :3], geom[row, 3:]
            q = (o - c0) / radii
            e = d / radii
            a = np.sum(e * e, axis=1)
            b = 2 * e @ q
            c = q @ q - 1
            disc = b * b - 4 * a * c
            for sign in (-1.0, 1.0):
                offer((-b + sign * np.sqrt(np.maximum(disc, 0))) / (2 * a), disc >= 0, row + 1)
    return best_t, best_id


def _camera_pose(scene, T_cam_lidar=KITTI_T_CAM2_VELO):
    T_world_lidar = np.asarray(scene.T_world_lidar, np.float64)
    return T_world_lidar @ np.linalg.inv(T_cam_lidar)


def _pixel_hits(frame):
    """Frame points projected with numpy: pixel rows/cols, mask of in-image points, non-silhouette mask."""
    p = frame.points_cam.astype(np.float64)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.floor(frame.K[0, 0] * p[:, 0] / z + frame.K[0, 2])
        v = np.floor(frame.K[1, 1] * p[:, 1] / z + frame.K[1, 2])
    H, W = frame.image_hw
    inside = (z > 0.1) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    return v[inside].astype(int), u[inside].astype(int), inside


def _silhouette(pixel_id):
    return ndimage.maximum_filter(pixel_id, size=3, mode="nearest") != ndimage.minimum_filter(pixel_id, size=3, mode="nearest")


# --------------------------------------------------------------------------- constants and contract


def test_constants_match_the_kitti_calibration_file(kitti_dir):
    path = kitti_dir / "odometry" / "sequences" / "90" / "calib.txt"
    rows = {}
    for line in path.read_text().splitlines():
        key, _, values = line.partition(":")
        rows[key.strip()] = np.array(values.split(), dtype=np.float64)
    P2 = rows["P2"].reshape(3, 4)
    Tr = np.vstack([rows["Tr"].reshape(3, 4), [0, 0, 0, 1]])
    T2 = np.eye(4)
    T2[0, 3] = P2[0, 3] / P2[0, 0]
    np.testing.assert_allclose(KITTI_T_CAM2_VELO, T2 @ Tr, rtol=0, atol=1e-12)
    np.testing.assert_allclose(KITTI_K, P2[:, :3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(FULL.K, [[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]], atol=1e-9)
    np.testing.assert_allclose(SMALL.K, np.diag([414 / 1242, 125 / 375, 1.0]) @ P2[:, :3], atol=1e-9)
    # The mount puts the LiDAR about 0.27 m behind and 0.08 m above cam2, as on the KITTI car.
    lidar_in_cam = KITTI_T_CAM2_VELO[:3, 3]
    assert -0.35 < lidar_in_cam[2] < -0.2 and -0.12 < lidar_in_cam[1] < -0.04


@pytest.mark.parametrize(
    "kwargs",
    [{"image_hw": (5, 100)}, {"image_hw": (100,)}, {"num_beams": 1}, {"elevation_min_deg": 5.0},
     {"azimuth_step_deg": 0.0}, {"max_range_m": -1.0}, {"range_noise_m": -0.1}, {"lidar_height_m": 0.0}],
)
def test_config_rejects_bad_options(kwargs):
    with pytest.raises(ValueError, match="SyntheticConfig"):
        SyntheticConfig(**kwargs)


@pytest.mark.parametrize("seed", [-1, 2**31, 1.5, True, "3"])
def test_bad_seed_is_rejected(seed):
    with pytest.raises(ValueError, match="seed"):
        synthetic_frame(seed, config=SMALL)


@pytest.mark.slow
def test_full_size_frame_contract_and_determinism():
    a, labels = synthetic_frame_and_labels(7, config=FULL)
    b = synthetic_frame(7, config=FULL)
    c = synthetic_frame(8, config=FULL)
    for name in ("image", "points_lidar", "reflectance", "points_cam", "K", "T_cam_lidar"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
    assert not np.array_equal(a.image, c.image)

    assert a.image.shape == (375, 1242, 3) and a.image.dtype == np.uint8
    n = a.points_lidar.shape[0]
    assert 50_000 < n < 144_000
    assert a.points_lidar.dtype == a.points_cam.dtype == a.reflectance.dtype == np.float32
    assert a.points_cam.shape == (n, 3) and a.reflectance.shape == (n,)
    assert a.K.dtype == a.T_cam_lidar.dtype == np.float64
    np.testing.assert_array_equal(a.K, KITTI_K)
    np.testing.assert_array_equal(a.T_cam_lidar, KITTI_T_CAM2_VELO)
    assert (a.sequence, a.frame_id) == ("synthetic", "7")
    expected_cam = a.points_lidar.astype(np.float64) @ KITTI_T_CAM2_VELO[:3, :3].T + KITTI_T_CAM2_VELO[:3, 3]
    np.testing.assert_allclose(a.points_cam, expected_cam, atol=1e-4)
    x, y = a.points_lidar[:, 0], a.points_lidar[:, 1]
    assert not np.any((np.abs(x) <= 3) & (np.abs(y) <= 3)), "ego box not removed"
    assert np.linalg.norm(a.points_lidar, axis=1).max() <= FULL.max_range_m + 0.2
    assert a.reflectance.min() >= 0 and a.reflectance.max() <= 1 and a.reflectance.std() > 0.05
    assert labels.pixel_id.shape == (375, 1242) and labels.point_id.shape == (n,)
    assert (labels.pixel_id == 0).mean() > 0.01, "no sky"


# --------------------------------------------------------------------------- geometry


def test_lidar_points_lie_on_their_primitives(small_frames):
    frame, labels = small_frames[0]
    scene = labels.scene
    T = np.asarray(scene.T_world_lidar, np.float64)
    p_l = frame.points_lidar.astype(np.float64)
    r_noisy = np.linalg.norm(p_l, axis=1)
    clean = p_l / r_noisy[:, None] * labels.point_range_clean[:, None]
    p = clean @ T[:3, :3].T + T[:3, 3]
    geom = np.asarray(scene.geom, np.float64)
    row = labels.point_id - 1
    g = geom[row]
    residual = np.full(p.shape[0], np.inf)
    plane = row == 0
    residual[plane] = np.abs(p[plane, 2])
    box = (row >= S.BOX_START) & (row < S.CYL_START)
    centre, half = (g[box, :3] + g[box, 3:]) / 2, (g[box, 3:] - g[box, :3]) / 2
    residual[box] = np.abs(np.max(np.abs(p[box] - centre) - half, axis=1))
    cyl = (row >= S.CYL_START) & (row < S.ELL_START)
    rho = np.hypot(p[cyl, 0] - g[cyl, 0], p[cyl, 1] - g[cyl, 1])
    side = np.where(p[cyl, 2] <= g[cyl, 4] + 1e-3, np.abs(rho - g[cyl, 2]), np.inf)
    cap = np.where(rho <= g[cyl, 2] + 1e-3, np.abs(p[cyl, 2] - g[cyl, 4]), np.inf)
    residual[cyl] = np.minimum(side, cap)
    ell = row >= S.ELL_START
    residual[ell] = np.abs(np.linalg.norm((p[ell] - g[ell, :3]) / g[ell, 3:], axis=1) - 1) * g[ell, 3:].min(axis=1)
    assert plane.any() and box.any() and cyl.any() and ell.any()
    tolerance = 2e-3 + 3e-5 * labels.point_range_clean
    assert np.all(residual <= tolerance), f"worst residual {residual.max():.4f} m"

    # Range noise: Gaussian, sigma = config.range_noise_m, unbiased.
    noise = r_noisy - labels.point_range_clean
    assert abs(noise.mean()) < 1e-3
    assert 0.9 * SMALL.range_noise_m < noise.std() < 1.1 * SMALL.range_noise_m
    assert np.abs(noise).max() < 6 * SMALL.range_noise_m


@pytest.mark.parametrize("which", ["fixed rig", "randomized"])
def test_nearest_hits_match_a_float64_reference(which, small_frames, randomized_frames):
    """The camera's rays come from the frame's own ``T_cam_lidar`` (KITTI's, or the scene's randomized mount)."""
    rng = np.random.default_rng(0)
    for frame, labels in (small_frames if which == "fixed rig" else randomized_frames)[:2]:
        scene = labels.scene
        # LiDAR rays with a return.
        T_wl = np.asarray(scene.T_world_lidar, np.float64)
        pick = rng.choice(frame.points_lidar.shape[0], 3000, replace=False)
        d_l = frame.points_lidar[pick].astype(np.float64)
        d_l /= np.linalg.norm(d_l, axis=1, keepdims=True)
        t_ref, id_ref = _reference_cast(scene, T_wl[:3, 3], d_l @ T_wl[:3, :3].T)
        same = id_ref == labels.point_id[pick]
        assert same.mean() > 0.995
        np.testing.assert_allclose(labels.point_range_clean[pick][same], t_ref[same], rtol=5e-5, atol=1e-4)

        # Camera rays through pixel centres, sky included.
        H, W = frame.image_hw
        rows, cols = rng.integers(0, H, 3000), rng.integers(0, W, 3000)
        K_inv = np.linalg.inv(frame.K)
        d_c = np.stack([cols + 0.5, rows + 0.5, np.ones(3000)], axis=1) @ K_inv.T
        d_c /= np.linalg.norm(d_c, axis=1, keepdims=True)
        T_wc = _camera_pose(scene, frame.T_cam_lidar)
        t_ref, id_ref = _reference_cast(scene, T_wc[:3, 3], d_c @ T_wc[:3, :3].T)
        got_id = labels.pixel_id[rows, cols]
        same = id_ref == got_id
        assert same.mean() > 0.995
        assert (got_id == 0).any() and np.all(np.isinf(t_ref[same & (got_id == 0)]))
        hit = same & (got_id > 0) & (t_ref < 1000.0)  # grazing road hits kilometres away lose float32 digits
        np.testing.assert_allclose(labels.pixel_depth[rows, cols][hit], (t_ref * d_c[:, 2])[hit], rtol=5e-5, atol=1e-4)


def test_lidar_scan_pattern(small_frames):
    frame, _ = small_frames[1]
    p = frame.points_lidar.astype(np.float64)
    elevation = np.arcsin(p[:, 2] / np.linalg.norm(p, axis=1))
    beams = np.radians(np.linspace(2.0, -24.9, 64))
    beam = np.abs(elevation[:, None] - beams[None, :]).argmin(axis=1)
    assert np.abs(elevation - beams[beam]).max() < 1e-5
    n_az = 2250
    azimuth = np.arctan2(p[:, 1], p[:, 0])
    column = np.round((azimuth + np.pi) / (2 * np.pi / n_az) - 0.5)
    assert np.abs(azimuth - (-np.pi + (column + 0.5) * 2 * np.pi / n_az)).max() < 1e-5
    order = beam * n_az + column
    assert np.all(np.diff(order) > 0), "points are not in beam-major scan order"
    assert len(np.unique(beam)) == 64


# --------------------------------------------------------------------------- camera / LiDAR agreement


@pytest.mark.parametrize("which", ["fixed rig", "randomized"])
def test_lidar_points_land_on_the_pixels_of_their_primitive(which, small_frames, randomized_frames):
    fractions, perturbed = [], []
    for frame, labels in (small_frames if which == "fixed rig" else randomized_frames)[:3]:
        sil = _silhouette(labels.pixel_id)
        v, u, inside = _pixel_hits(frame)
        keep = ~sil[v, u]
        assert keep.sum() > 5000
        match = labels.pixel_id[v, u][keep] == labels.point_id[inside][keep]
        fractions.append(match.mean())
        # The rendered depth agrees with the point's depth where the ids agree.
        z_pix = labels.pixel_depth[v, u][keep][match]
        z_pt = frame.points_cam[inside, 2][keep][match]
        assert np.median(np.abs(z_pix - z_pt) / z_pt) < 0.01

        # The same test with a 1 deg error in the extrinsic fails: it can tell.
        G = _rotated(np.eye(4), 0, 1.0)
        points = frame.points_cam.astype(np.float64) @ G[:3, :3].T
        moved = dataclasses.replace(frame, points_cam=points.astype(np.float32))
        v, u, inside = _pixel_hits(moved)
        keep = ~sil[v, u]
        perturbed.append((labels.pixel_id[v, u][keep] == labels.point_id[inside][keep]).mean())
    assert min(fractions) >= 0.98, fractions
    assert max(perturbed) < 0.97, perturbed


def test_scenes_contain_a_street(small_frames):
    cat = category_of_id()
    seen = set()
    for _, labels in small_frames:
        present = set(np.unique(cat[labels.pixel_id]).tolist())
        for name in ("sky", "road", "sidewalk", "building"):
            assert CATEGORY_NAMES.index(name) in present, name
        assert {S.CAR_BODY, S.CAR_CABIN} & present
        seen |= present
    assert seen == set(range(len(CATEGORY_NAMES))), sorted(set(range(len(CATEGORY_NAMES))) - seen)


def test_vmap_over_seeds_matches_single_scenes():
    seeds = jnp.arange(3, dtype=jnp.int32)
    batched = jax.device_get(jitted_renderer(SMALL, batched=True)(seeds))
    single = jitted_renderer(SMALL)
    for i in range(3):
        one = jax.device_get(single(seeds[i]))
        for name in ("image", "pixel_id", "lidar_id", "lidar_hit", "lidar_valid"):
            np.testing.assert_array_equal(batched[name][i], one[name], err_msg=name)
        for name in ("pixel_depth", "lidar_points", "lidar_range_clean", "lidar_reflectance"):
            np.testing.assert_allclose(batched[name][i], one[name], atol=1e-3, err_msg=name)
    assert not np.array_equal(batched["image"][0], batched["image"][1])


# --------------------------------------------------------------------------- edge alignment


def _reference_score(image, edge_points, K, T):
    """The documented score at given silhouette points, recomputed with scipy filters and explicit pixel floors."""
    grey = image.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    mag = np.hypot(ndimage.sobel(grey, axis=1, mode="mirror"), ndimage.sobel(grey, axis=0, mode="mirror"))
    mag = ndimage.maximum_filter(mag, size=3, mode="nearest")
    q = edge_points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    q = q[q[:, 2] > NEAR_PLANE_M]
    u = np.floor(K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2]).astype(int)
    v = np.floor(K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2]).astype(int)
    ok = (u >= 0) & (u < image.shape[1]) & (v >= 0) & (v < image.shape[0])
    return mag[v[ok], u[ok]].mean() / mag.mean()


def test_edge_alignment_score_matches_its_definition(small_frames):
    """The score against scipy's filters, at the silhouette points of the project's one rule
    (``align.lidar_edge_points``, tested on hand-built scans in tests/test_align.py)."""
    frame, _ = small_frames[2]
    edge_points, _ = lidar_edge_points(frame.points_lidar)
    expected = _reference_score(frame.image, edge_points, frame.K, frame.T_cam_lidar)
    got = edge_alignment_score(frame.image, frame.points_lidar, frame.K, frame.T_cam_lidar)
    np.testing.assert_allclose(got, expected, rtol=1e-4)
    behind = frame.T_cam_lidar.copy()
    behind[2, 3] -= 1000.0  # every point 1 km behind the camera
    with pytest.raises(ValueError, match="projects into"):
        edge_alignment_score(frame.image, frame.points_lidar, frame.K, behind)
    with pytest.raises(ValueError, match="edge_points must be"):
        edge_alignment_score(frame.image, frame.points_lidar, frame.K, frame.T_cam_lidar, edge_points=edge_points[:, :2])


def _scores(frames):
    out = []
    for f in frames:
        edges, _ = lidar_edge_points(f.points_lidar)
        row = [edge_alignment_score(f.image, f.points_lidar, f.K, f.T_cam_lidar, edge_points=edges)]
        for axis in range(3):
            for deg in (-1.0, 1.0):
                T = _rotated(f.T_cam_lidar, axis, deg)
                row.append(edge_alignment_score(f.image, f.points_lidar, f.K, T, edge_points=edges))
        out.append(row)
    return np.array(out)


@pytest.mark.slow
def test_edge_alignment_peaks_at_the_true_extrinsic_on_synthetic_frames(full_frames):
    scores = _scores(full_frames).mean(axis=0)
    assert scores[0] > 1.5, scores
    assert np.all(scores[0] > scores[1:]), np.round(scores, 3)


def test_edge_alignment_peaks_at_the_true_extrinsic_on_kitti_frames(kitti_dir):
    from lccnet_jax.data.kitti import KittiOdometry

    odometry = KittiOdometry(kitti_dir / "odometry", "90")
    scores = _scores([odometry[i] for i in range(6)]).mean(axis=0)
    assert scores[0] > 1.2, scores
    assert np.all(scores[0] > scores[1:]), np.round(scores, 3)


# --------------------------------------------------------------------------- randomized sensors and scenes


def test_variation_draws_come_last_and_stay_in_their_ranges():
    """The same key with and without a variation: the same street, another sensor height, attitude and mount."""
    v = S.SceneVariation(lidar_height_m=0.3, tilt_deg=3.0, yaw_deg=15.0, rig_translation_m=0.5, rig_rotation_deg=8.0)
    heights, offsets, angles, attitudes = [], [], [], []
    for seed in range(12):
        key = jax.random.key(seed)
        a, b = jax.device_get(S.sample_scene(key)), jax.device_get(S.sample_scene(key, variation=v))
        for field in ("geom", "active", "color", "color2", "params", "road", "light", "texture_seed"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
        np.testing.assert_array_equal(a.rig_delta, np.eye(4))
        assert a.T_world_lidar[2, 3] == np.float32(1.73)
        heights.append(b.T_world_lidar[2, 3])
        R = np.asarray(b.rig_delta[:3, :3], np.float64)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        offsets.append(b.rig_delta[:3, 3])
        angles.append(Rotation.from_matrix(R).as_euler("ZYX", degrees=True))  # R = Rz Ry Rx
        attitudes.append(Rotation.from_matrix(np.asarray(b.T_world_lidar[:3, :3], np.float64)).as_euler("ZYX", degrees=True))
    heights, offsets, angles, attitudes = map(np.asarray, (heights, offsets, angles, attitudes))
    assert np.all(np.abs(heights - 1.73) <= 0.3 + 1e-6) and heights.std() > 0.1
    assert np.all(np.abs(offsets) <= 0.5 + 1e-6) and offsets.std() > 0.15
    assert np.all(np.abs(angles) <= 8.0 + 1e-4) and angles.std() > 2.5
    assert np.all(np.abs(attitudes[:, 0]) <= 15.0 + 1e-4) and np.all(np.abs(attitudes[:, 1:]) <= 3.0 + 1e-4)


def test_randomized_frames_carry_their_own_extrinsic(randomized_frames):
    for frame, labels in randomized_frames:
        delta = np.asarray(labels.scene.rig_delta, np.float64)
        np.testing.assert_allclose(frame.T_cam_lidar, delta @ KITTI_T_CAM2_VELO, atol=1e-12)
        assert np.abs(frame.T_cam_lidar - KITTI_T_CAM2_VELO).max() > 1e-3
        np.testing.assert_allclose(frame.points_cam, frame.points_lidar @ frame.T_cam_lidar[:3, :3].T
                                   + frame.T_cam_lidar[:3, 3], atol=1e-4)


def test_hdl64e_beam_layout(randomized_frames):
    """Elevations of the returns against the HDL-64E table written out here: 2 - k/3 deg, then -8.83 - k/2 deg."""
    table = np.radians(np.concatenate([[2.0 - k / 3.0 for k in range(32)], [-8.83 - k / 2.0 for k in range(32)]]))
    p = randomized_frames[0][0].points_lidar.astype(np.float64)
    elevation = np.arcsin(p[:, 2] / np.linalg.norm(p, axis=1))
    beam = np.abs(elevation[:, None] - table[None, :]).argmin(axis=1)
    assert np.abs(elevation - table[beam]).max() < 1e-5
    assert len(np.unique(beam)) == 64


def test_vegetation_facades_and_open_roads():
    """Open-road scenes: every facade is foliage (green, textured) and the sidewalks are grass verges (full size:
    the leaves are finer than a pixel of the small image)."""
    config = SyntheticConfig(vegetation=0.0, open_road=1.0)
    frame, labels = synthetic_frame_and_labels(3, config=config)
    scene = labels.scene
    rows = slice(S._BUILDING0, S._BUILDING0 + 2 * S.N_BUILDINGS_PER_SIDE)
    assert np.all(scene.params[rows, 5] == S.FOLIAGE_STYLE) and np.all(scene.params[S._SIDEWALK0:S._SIDEWALK0 + 2, 3] == 1)
    heights = scene.geom[rows, 5]
    assert np.all(((heights >= 1.2) & (heights <= 3.5)) | ((heights >= 6.0) & (heights <= 16.0)))
    image = frame.image.astype(np.float64)
    for category in (S.BUILDING, S.SIDEWALK):
        pix = image[labels.pixel_category == category]
        assert len(pix) > 500, CATEGORY_NAMES[category]
        r, g, b = np.median(pix, axis=0)
        assert g > r and g > b, (CATEGORY_NAMES[category], r, g, b)
    # Leaf texture: the grey-level gradient on foliage is several times that of the smooth sky (sensor noise only).
    grey = frame.image.astype(np.float64).mean(axis=2)
    grad = np.hypot(ndimage.sobel(grey, 0), ndimage.sobel(grey, 1))
    inner = lambda mask: ndimage.binary_erosion(mask, iterations=2)
    foliage, sky = grad[inner(labels.pixel_category == S.BUILDING)].mean(), grad[inner(labels.pixel_id == 0)].mean()
    assert foliage > 2.5 * sky, (foliage, sky)
