"""Input preparation against torch's F.interpolate (bilinear, align_corners=False).

Tolerance 1e-5 absolute on ImageNet-normalised values (float32 arithmetic in a
different order). Without torch, an independent numpy bilinear implementation
is the reference.
"""

from __future__ import annotations

import numpy as np
import pytest

from lccnet_jax import geometry as g

try:
    import torch
    import torch.nn.functional as F
except ImportError:  # pragma: no cover - torch is in the test extra
    torch = None


def _numpy_bilinear(x, out_hw):
    """Half-pixel-centre bilinear resize of (H, W, C), edge-clamped, no antialias."""
    H, W = x.shape[:2]
    oh, ow = out_hw

    def coords(n_out, n_in):
        c = (np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5
        c = np.clip(c, 0, n_in - 1)
        lo = np.floor(c).astype(int)
        hi = np.minimum(lo + 1, n_in - 1)
        return lo, hi, c - lo

    y0, y1, fy = coords(oh, H)
    x0, x1, fx = coords(ow, W)
    top = x[y0][:, x0] * (1 - fx)[None, :, None] + x[y0][:, x1] * fx[None, :, None]
    bot = x[y1][:, x0] * (1 - fx)[None, :, None] + x[y1][:, x1] * fx[None, :, None]
    return top * (1 - fy)[:, None, None] + bot * fy[:, None, None]


def _reference_rgb(image_u8, native_hw):
    """The original pipeline: normalise at native size, zero-pad to 384x1280, resize."""
    h, w = native_hw
    x = (image_u8[:h, :w].astype(np.float32) / 255.0 - np.array(g.IMAGENET_MEAN, np.float32)) / np.array(
        g.IMAGENET_STD, np.float32
    )
    canvas = np.zeros(g.CANVAS_HW + (3,), np.float32)
    canvas[:h, :w] = x
    if torch is not None:
        t = torch.from_numpy(canvas).permute(2, 0, 1)[None]
        out = F.interpolate(t, size=list(g.NETWORK_HW), mode="bilinear", align_corners=False)
        return out[0].permute(1, 2, 0).numpy()
    return _numpy_bilinear(canvas, g.NETWORK_HW)


def test_numpy_reference_agrees_with_torch():
    if torch is None:
        pytest.skip("torch not installed")
    x = np.random.default_rng(0).normal(size=(37, 61, 2)).astype(np.float32)
    t = F.interpolate(torch.from_numpy(x).permute(2, 0, 1)[None], size=[16, 24], mode="bilinear", align_corners=False)
    np.testing.assert_allclose(_numpy_bilinear(x, (16, 24)), t[0].permute(1, 2, 0).numpy(), atol=1e-5)


@pytest.mark.parametrize("in_hw,out_hw", [((384, 1280), (256, 512)), ((37, 61), (16, 24)), ((10, 12), (25, 31))])
def test_resize_bilinear_matches_reference(in_hw, out_hw):
    x = np.random.default_rng(1).normal(size=(2,) + in_hw + (3,)).astype(np.float32)
    got = np.asarray(g.resize_bilinear(x, out_hw))
    for b in range(2):
        if torch is not None:
            ref = F.interpolate(torch.from_numpy(x[b]).permute(2, 0, 1)[None], size=list(out_hw), mode="bilinear", align_corners=False)
            ref = ref[0].permute(1, 2, 0).numpy()
        else:
            ref = _numpy_bilinear(x[b], out_hw)
        np.testing.assert_allclose(got[b], ref, atol=1e-5)


def test_prepare_rgb_equals_original_pipeline_with_mixed_native_sizes():
    rng = np.random.default_rng(2)
    sizes = [(375, 1242), (370, 1224)]
    canvas = np.zeros((2,) + g.CANVAS_HW + (3,), np.uint8)
    refs = []
    for b, (h, w) in enumerate(sizes):
        img = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
        canvas[b, :h, :w] = img
        refs.append(_reference_rgb(img, (h, w)))
    got = np.asarray(g.prepare_rgb(canvas, native_hw=np.asarray(sizes)))
    assert got.shape == (2, 256, 512, 3) and got.dtype == np.float32
    for b in range(2):
        np.testing.assert_allclose(got[b], refs[b], atol=1e-5)


def test_prepare_rgb_pads_native_size_input():
    img = np.random.default_rng(3).integers(0, 256, size=(1, 375, 1242, 3), dtype=np.uint8)
    got = np.asarray(g.prepare_rgb(img))
    np.testing.assert_allclose(got[0], _reference_rgb(img[0], (375, 1242)), atol=1e-5)


def test_prepare_depth_scales_pads_and_masks():
    rng = np.random.default_rng(4)
    depth = np.zeros((1,) + g.CANVAS_HW, np.float32)
    mask = rng.random((375, 1242)) < 0.05
    depth[0, :375, :1242][mask] = rng.uniform(1, 80, mask.sum())
    depth[0, 375:, :] = 50.0  # outside the native region (rows and columns): must be zeroed
    depth[0, :, 1242:] = 50.0
    got = np.asarray(g.prepare_depth(depth, native_hw=np.array([[375, 1242]])))
    clean = depth[0].copy()
    clean[375:, :] = 0.0
    clean[:, 1242:] = 0.0
    if torch is not None:
        ref = F.interpolate(torch.from_numpy(clean / 80.0)[None, None], size=[256, 512], mode="bilinear", align_corners=False)[0, 0].numpy()
    else:
        ref = _numpy_bilinear(clean[..., None] / 80.0, (256, 512))[..., 0]
    assert got.shape == (1, 256, 512, 1)
    np.testing.assert_allclose(got[0, ..., 0], ref, atol=1e-6)


def test_prepare_rejects_bad_shapes():
    with pytest.raises(ValueError, match="image must have shape"):
        g.prepare_rgb(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="does not fit the canvas"):
        g.prepare_rgb(np.zeros((1, 400, 1300, 3), np.uint8))
    with pytest.raises(ValueError, match="depth must have shape"):
        g.prepare_depth(np.zeros((1, 10, 10, 1), np.float32))


# ----------------------------------------------------------------------------- resample="antialias"


@pytest.mark.skipif(torch is None, reason="torch not installed")
@pytest.mark.parametrize("out_hw", [(16, 32), (16, 52)])
def test_antialiased_rgb_matches_torch_antialias(out_hw):
    """prepare_rgb(resample="antialias") = torch's bilinear interpolate with antialias=True, native mask first."""
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (2, 44, 150, 3), dtype=np.uint8)
    native_hw = np.array([[44, 150], [40, 131]])
    canvas_hw = (48, 160)
    out = np.asarray(g.prepare_rgb(image, native_hw=native_hw, canvas_hw=canvas_hw, out_hw=out_hw, resample="antialias"))
    x = (image.astype(np.float32) / 255.0 - np.array(g.IMAGENET_MEAN, np.float32)) / np.array(g.IMAGENET_STD, np.float32)
    canvas = np.zeros((2,) + canvas_hw + (3,), np.float32)
    for b, (h, w) in enumerate(native_hw):
        canvas[b, :h, :w] = x[b, :h, :w]
    ref = F.interpolate(torch.from_numpy(canvas).permute(0, 3, 1, 2), size=out_hw, mode="bilinear",
                        align_corners=False, antialias=True).permute(0, 2, 3, 1).numpy()
    np.testing.assert_allclose(out, ref, atol=1e-5)


@pytest.mark.skipif(torch is None, reason="torch not installed")
@pytest.mark.parametrize("mode", ["antialias_grey", "antialias_edges"])
def test_grey_and_edge_inputs_against_numpy_and_torch(mode):
    """Luminance (BT.601) or its Sobel magnitude over the image mean (scipy, float64, the native image less
    its border), on the canvas, then torch's antialiased resize."""
    from scipy import ndimage

    rng = np.random.default_rng(4)
    image = rng.integers(0, 256, (2, 44, 150, 3), dtype=np.uint8)
    native_hw = np.array([[44, 150], [40, 131]])
    canvas_hw, out_hw = (48, 160), (16, 52)
    out = np.asarray(g.prepare_rgb(image, native_hw=native_hw, canvas_hw=canvas_hw, out_hw=out_hw, resample=mode))
    canvas = np.zeros((2,) + canvas_hw + (3,), np.float32)
    for b, (h, w) in enumerate(native_hw):
        luma = image[b, :h, :w].astype(np.float64) @ np.array([0.299, 0.587, 0.114])
        if mode == "antialias_grey":
            x = (luma[..., None] / 255.0 - np.array(g.IMAGENET_MEAN)) / np.array(g.IMAGENET_STD)
        else:
            padded = np.zeros(canvas_hw)
            padded[:h, :w] = luma / 255.0
            mag = np.hypot(ndimage.correlate(padded, [[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]], mode="constant"),
                           ndimage.correlate(padded, [[-1, -2, -1], [0, 0, 0], [1, 2, 1]], mode="constant"))[:h, :w]
            inner = np.zeros((h, w), bool)
            inner[1:-1, 1:-1] = True
            mag = np.where(inner, mag, 0.0)
            x = np.repeat((np.clip(mag / (mag[inner].mean() + 1e-3), 0, 8) - 1)[..., None], 3, axis=-1)
        canvas[b, :h, :w] = x
    ref = F.interpolate(torch.from_numpy(canvas).permute(0, 3, 1, 2), size=out_hw, mode="bilinear",
                        align_corners=False, antialias=True).permute(0, 2, 3, 1).numpy()
    np.testing.assert_allclose(out, ref, atol=2e-4)


def _numpy_input_zbuffer(points, K, valid, native_hw, canvas_hw, out_hw):
    """Nearest depth per input pixel over its canvas footprint, float64 loops: the antialias reference."""
    sy, sx = out_hw[0] / canvas_hw[0], out_hw[1] / canvas_hw[1]
    out = np.zeros(out_hw)
    for p, ok in zip(points.astype(np.float64), valid):
        if not ok or p[2] <= g.NEAR_PLANE_M:
            continue
        u, v, _ = (K.astype(np.float64) @ p) / p[2]
        if not (0 <= u < native_hw[1] and 0 <= v < native_hw[0]):
            continue
        r, c = int(np.floor(v * sy)), int(np.floor(u * sx))
        if out[r, c] == 0 or p[2] < out[r, c]:
            out[r, c] = p[2]
    return out / g.DEPTH_SCALE_M


def test_antialiased_depth_keeps_every_point_of_each_footprint():
    """depth_input(resample="antialias"): every visible point inside the native image reaches the
    input pixel whose canvas footprint holds it, the nearest one winning (against float64 loops).
    Points are placed away from footprint borders, so float32 rounding cannot move one across."""
    rng = np.random.default_rng(5)
    canvas_hw, out_hw, n = (48, 160), (16, 32), 600
    K = np.array([[60.0, 0.0, 70.0], [0.0, 60.0, 20.0], [0.0, 0.0, 1.0]], np.float32)
    # Canvas pixel centres of footprint interiors (u = 5c + 1.2..3.8, v = 3r + 0.7..2.3), back-projected at random depths.
    u = 5 * rng.integers(0, 32, n) + rng.uniform(1.2, 3.8, n)
    v = 3 * rng.integers(0, 16, n) + rng.uniform(0.7, 2.3, n)
    z = rng.uniform(2.0, 70.0, n)
    pts = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1).astype(np.float32)
    pts[:20, 2] *= -1  # behind the camera
    valid = np.ones(n, bool)
    valid[-30:] = False  # padding
    native_hw = np.array([45, 141])
    out = np.asarray(g.depth_input(pts[None], K[None], canvas_hw=canvas_hw, out_hw=out_hw, valid=valid[None],
                                   native_hw=native_hw[None], resample="antialias"))[0, ..., 0]
    ref = _numpy_input_zbuffer(pts, K, valid, native_hw, canvas_hw, out_hw)
    assert (ref > 0).sum() > 200
    np.testing.assert_allclose(out, ref, rtol=1e-6, atol=1e-7)
    # The original resize reads one canvas pixel per input pixel: far fewer points reach the input.
    orig = np.asarray(g.depth_input(pts[None], K[None], canvas_hw=canvas_hw, out_hw=out_hw, valid=valid[None],
                                    native_hw=native_hw[None]))[0, ..., 0]
    assert (orig > 0).sum() < 0.5 * (ref > 0).sum()


def test_original_depth_input_is_canvas_zbuffer_then_resize():
    """depth_input(resample="original") = the original code's order: Z-buffer on the canvas, then the
    non-antialiased bilinear resize (reference: numpy loops + the numpy bilinear above)."""
    rng = np.random.default_rng(6)
    canvas_hw, out_hw = (24, 40), (8, 16)
    K = np.array([[20.0, 0.0, 20.0], [0.0, 20.0, 12.0], [0.0, 0.0, 1.0]], np.float32)
    pts = np.stack([rng.uniform(-8, 8, 400), rng.uniform(-4, 4, 400), rng.uniform(1, 30, 400)], -1).astype(np.float32)
    native_hw = np.array([22, 37])
    canvas = np.zeros(canvas_hw)
    for p in pts.astype(np.float64):
        u, v, _ = (K.astype(np.float64) @ p) / p[2]
        r, c = int(np.floor(v)), int(np.floor(u))
        if 0 <= r < canvas_hw[0] and 0 <= c < canvas_hw[1] and (canvas[r, c] == 0 or p[2] < canvas[r, c]):
            canvas[r, c] = p[2]
    canvas[native_hw[0]:, :] = 0
    canvas[:, native_hw[1]:] = 0
    ref = _numpy_bilinear(canvas[..., None] / g.DEPTH_SCALE_M, out_hw)
    out = np.asarray(g.depth_input(pts[None], K[None], canvas_hw=canvas_hw, out_hw=out_hw, native_hw=native_hw[None]))
    np.testing.assert_allclose(out[0], ref, atol=1e-6)


def test_resample_mode_is_checked():
    with pytest.raises(ValueError, match="resample must be one of"):
        g.prepare_rgb(np.zeros((1, 8, 8, 3), np.uint8), canvas_hw=(8, 8), out_hw=(4, 4), resample="area")
    with pytest.raises(ValueError, match="resample must be one of"):
        g.depth_input(np.zeros((1, 4, 3), np.float32), np.eye(3, dtype=np.float32)[None], canvas_hw=(8, 8),
                      out_hw=(4, 4), resample="nearest")
