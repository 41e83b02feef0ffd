"""Network input preparation: normalise, pad to the canvas, resize.

LCCNet's protocol (docs/REFERENCE.md, "Input processing"): the RGB image is
ImageNet-normalised, the depth image divided by 80 m; both are zero-padded on
the right and bottom to a fixed 384x1280 canvas (zeros *after*
normalisation), then resized to 256x512 with bilinear interpolation, half-pixel
centres and no antialiasing, which is what
``torch.nn.functional.interpolate(mode="bilinear", align_corners=False)`` does.

Images are NHWC. Images of different native sizes are batched on the canvas;
``native_hw`` marks the valid top-left region of each, and everything outside
it is zeroed, so a batch behaves as if each image had been padded alone.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from lccnet_jax.geometry.projection import depth_image, project_points

Array = jnp.ndarray

CANVAS_HW = (384, 1280)
NETWORK_HW = (256, 512)
DEPTH_SCALE_M = 80.0
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# How the canvas becomes the network input (see prepare_rgb and depth_input):
#   "original":  the original code's bilinear resize without antialiasing, of the RGB
#                image and of the canvas-size Z-buffer (parity with its checkpoints);
#   "antialias": an antialiased (triangle-filter) resize of the RGB image and a Z-buffer
#                built directly on the input grid, so that every point reaches the input;
#   "antialias_grey":  "antialias" of the image's luminance in all three channels (no colour:
#                real and synthetic colours differ more than their structure);
#   "antialias_edges": "antialias" of the luminance's Sobel gradient magnitude, divided by its
#                mean over the image (no colour, no exposure: edges alone), in all three channels.
RESAMPLE_MODES = ("original", "antialias", "antialias_grey", "antialias_edges")
_LUMA = (0.299, 0.587, 0.114)  # ITU-R BT.601


def _check_resample(resample: str) -> None:
    if resample not in RESAMPLE_MODES:
        raise ValueError(f"resample must be one of {RESAMPLE_MODES}, got {resample!r}")


def resize_bilinear(x: Array, out_hw: tuple[int, int], *, antialias: bool = False) -> Array:
    """Bilinear resize of the two axes before the last, half-pixel centres.

    Args:
      x: ``(..., H, W, C)`` float array.
      out_hw: static ``(height, width)``.
      antialias: when downsampling, widen the triangle kernel by the scale
        factor (every input pixel contributes, as ``PIL``'s bilinear resize).

    Returns:
      ``(..., out_h, out_w, C)``. Without antialiasing this equals torch's
      ``F.interpolate(mode="bilinear", align_corners=False)`` on the same
      data; with it, ``F.interpolate(..., antialias=True)``.
    """
    x = jnp.asarray(x)
    if x.ndim < 3:
        raise ValueError(f"resize_bilinear expects (..., H, W, C), got shape {x.shape}")
    shape = x.shape[:-3] + (int(out_hw[0]), int(out_hw[1])) + x.shape[-1:]
    return jax.image.resize(x, shape, method="linear", antialias=antialias)


def pad_to_canvas(x: Array, canvas_hw: tuple[int, int] = CANVAS_HW) -> Array:
    """Zero-pads ``(..., H, W, C)`` on the bottom and right to ``canvas_hw``."""
    h, w = x.shape[-3], x.shape[-2]
    if h > canvas_hw[0] or w > canvas_hw[1]:
        raise ValueError(f"image of size {(h, w)} does not fit the canvas {tuple(canvas_hw)}")
    pad = [(0, 0)] * (x.ndim - 3) + [(0, canvas_hw[0] - h), (0, canvas_hw[1] - w), (0, 0)]
    return jnp.pad(x, pad)


def native_mask(native_hw: Array | None, image_hw: tuple[int, int], batch_shape, *, border: int = 0) -> Array:
    """``batch_shape + (H, W, 1)`` bool mask of the valid top-left region of each image.

    ``border`` pixels on each side of that region are left out (``border=1``:
    the pixels a 3x3 filter computes from the region alone).
    """
    H, W = image_hw
    if native_hw is None and border == 0:
        return jnp.ones(tuple(batch_shape) + (H, W, 1), dtype=bool)
    hw = jnp.asarray((H, W)) if native_hw is None else jnp.asarray(native_hw)
    rows = (jnp.arange(H)[:, None] >= border) & (jnp.arange(H)[:, None] < hw[..., 0, None, None] - border)
    cols = (jnp.arange(W)[None, :] >= border) & (jnp.arange(W)[None, :] < hw[..., 1, None, None] - border)
    mask = (rows & cols)[..., None]
    return jnp.broadcast_to(mask, tuple(batch_shape) + (H, W, 1))


def normalize_image(image: Array) -> Array:
    """uint8 (or [0, 255] float) RGB ``(..., 3)`` -> ImageNet-normalised float32."""
    x = jnp.asarray(image, jnp.float32) / 255.0
    mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
    std = jnp.asarray(IMAGENET_STD, jnp.float32)
    return (x - mean) / std


def prepare_rgb(
    image: Array,
    *,
    native_hw: Array | None = None,
    canvas_hw: tuple[int, int] = CANVAS_HW,
    out_hw: tuple[int, int] = NETWORK_HW,
    resample: str = "original",
) -> Array:
    """RGB network input.

    Args:
      image: ``(B, H, W, 3)`` uint8 RGB (or float in [0, 255]); either at native
        size or already on the canvas.
      native_hw: optional ``(B, 2)`` int native ``(height, width)`` of each image
        on the canvas; pixels outside are zeroed after normalisation.
      canvas_hw: padding target, ``(384, 1280)`` for KITTI.
      out_hw: network input size, ``(256, 512)``.
      resample: one of :data:`RESAMPLE_MODES`.

    Returns:
      ``(B, out_h, out_w, 3)`` float32, ImageNet-normalised.
    """
    _check_resample(resample)
    if image.ndim != 4 or image.shape[-1] != 3:
        raise ValueError(f"image must have shape (B, H, W, 3), got {image.shape}")
    batch = image.shape[:1]
    if resample in ("antialias_grey", "antialias_edges"):
        x = pad_to_canvas(jnp.asarray(image, jnp.float32), canvas_hw)
        luma = jnp.tensordot(x, jnp.asarray(_LUMA, jnp.float32), axes=([-1], [0]))[..., None]
        if resample == "antialias_grey":
            x = normalize_image(jnp.repeat(luma, 3, axis=-1))
        else:
            x = _edges(luma / 255.0, native_mask(native_hw, canvas_hw, batch, border=1))
    else:
        x = pad_to_canvas(normalize_image(image), canvas_hw)
    x = jnp.where(native_mask(native_hw, canvas_hw, batch), x, 0.0)
    return resize_bilinear(x, out_hw, antialias=resample != "original")


def _edges(luma: Array, inner: Array) -> Array:
    """``(B, H, W, 1)`` luminance in [0, 1] -> ``(B, H, W, 3)`` Sobel magnitude over its image mean, minus 1.

    Only ``inner`` pixels (the native image less its border) count: the
    gradient is 0 elsewhere, and the mean is taken over them, so the input
    depends neither on exposure nor on how much texture a scene has overall;
    values are clipped to [0, 8] before the shift.
    """
    kx = jnp.asarray([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]], jnp.float32)
    kernel = jnp.stack([kx, kx.T], axis=-1)[:, :, None, :]  # (3, 3, 1, 2) HWIO
    grad = jax.lax.conv_general_dilated(luma, kernel, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    magnitude = jnp.where(inner, jnp.sqrt(jnp.sum(grad * grad, axis=-1, keepdims=True) + 1e-12), 0.0)
    mean = jnp.sum(magnitude, axis=(1, 2, 3), keepdims=True) / jnp.maximum(
        jnp.sum(inner, axis=(1, 2, 3), keepdims=True), 1.0)
    return jnp.repeat(jnp.clip(magnitude / (mean + 1e-3), 0.0, 8.0) - 1.0, 3, axis=-1)


def prepare_depth(
    depth: Array,
    *,
    native_hw: Array | None = None,
    canvas_hw: tuple[int, int] = CANVAS_HW,
    out_hw: tuple[int, int] = NETWORK_HW,
    depth_scale_m: float = DEPTH_SCALE_M,
) -> Array:
    """Depth network input.

    Args:
      depth: ``(B, H, W)`` depth image in metres (0 = no point), native size or
        on the canvas.
      native_hw: optional ``(B, 2)``; depth outside the native region is zeroed
        (the original drops points that fall outside the native image).
      canvas_hw, out_hw: as in :func:`prepare_rgb`.
      depth_scale_m: divisor, 80 m.

    Returns:
      ``(B, out_h, out_w, 1)`` float32, depth / 80.
    """
    if depth.ndim != 3:
        raise ValueError(f"depth must have shape (B, H, W), got {depth.shape}")
    x = pad_to_canvas(jnp.asarray(depth, jnp.float32)[..., None] / depth_scale_m, canvas_hw)
    x = jnp.where(native_mask(native_hw, canvas_hw, x.shape[:1]), x, 0.0)
    return resize_bilinear(x, out_hw)


def depth_input(
    points_seen: Array,
    K: Array,
    *,
    canvas_hw: tuple[int, int] = CANVAS_HW,
    out_hw: tuple[int, int] = NETWORK_HW,
    valid: Array | None = None,
    native_hw: Array | None = None,
    resample: str = "original",
    depth_scale_m: float = DEPTH_SCALE_M,
) -> Array:
    """Depth network input of a cloud as the camera sees it: Z-buffer, then resize.

    ``"original"`` builds the Z-buffer on the canvas and resizes it with
    :func:`prepare_depth` (bilinear, no antialias: at 384x1280 -> 128x256 an
    input pixel reads one canvas pixel in 15, so most points never reach the
    network). ``"antialias"`` builds the Z-buffer on the input grid itself:
    with ``K_in = diag(w/W, h/H, 1) K`` an input pixel covers its whole
    footprint on the canvas and keeps the nearest point that falls in it.

    Args:
      points_seen: ``(B, P, 3)`` camera-frame cloud, metres.
      K: ``(B, 3, 3)`` intrinsics of the native image (canvas pixels).
      canvas_hw, out_hw: canvas and network input sizes (static).
      valid: optional ``(B, P)`` bool, False on padding points.
      native_hw: optional ``(B, 2)``; points that fall outside the native
        image are dropped (the canvas padding holds no depth).
      resample: one of :data:`RESAMPLE_MODES`.
      depth_scale_m: divisor, 80 m.

    Returns:
      ``(B, out_h, out_w, 1)`` float32, depth / 80 (0 = empty).
    """
    _check_resample(resample)
    canvas_hw = (int(canvas_hw[0]), int(canvas_hw[1]))
    out_hw = (int(out_hw[0]), int(out_hw[1]))
    if resample == "original":
        depth = depth_image(points_seen, K, image_hw=canvas_hw, valid=valid)
        return prepare_depth(depth, native_hw=native_hw, canvas_hw=canvas_hw, out_hw=out_hw,
                             depth_scale_m=depth_scale_m)
    K = jnp.asarray(K, jnp.float32)
    if native_hw is not None:
        uv, _ = project_points(jnp.asarray(points_seen, jnp.float32), K)
        native_hw = jnp.asarray(native_hw)
        inside = (uv[..., 0] < native_hw[..., None, 1]) & (uv[..., 1] < native_hw[..., None, 0])
        valid = inside if valid is None else jnp.asarray(valid, bool) & inside
    scale = jnp.asarray([out_hw[1] / canvas_hw[1], out_hw[0] / canvas_hw[0], 1.0], jnp.float32)
    depth = depth_image(points_seen, scale[:, None] * K, image_hw=out_hw, valid=valid)
    return (depth.astype(jnp.float32) / depth_scale_m)[..., None]
