"""Correlation (cost volume) between two feature maps.

Contract: both inputs are NHWC ``(B, H, W, C)`` floating arrays of the same
shape; the output is ``(B, H, W, (2d+1)**2)`` in the input dtype, where
``d = max_displacement``. Output channel ``(dy + d) * (2d + 1) + (dx + d)``
holds, for ``dy, dx`` in ``[-d, d]``,

    cv[b, y, x, k] = (1 / C) * sum_c f1[b, y, x, c] * f2[b, y + dy, x + dx, c]

with ``f2`` read as zero outside the map. This is the flownet2 correlation
kernel as LCCNet configures it (pad ``d``, kernel size 1, strides 1,
normalised by ``kernel_size**2 * C``), written in plain jnp so that it jits,
differentiates and runs on any backend.

Two functions compute these numbers:

- :func:`correlation`, the one the model uses: the map is cut into 8x16 query
  tiles (``PUBLIC_TILE_HW``; LCCNet's 8x16 map is a single tile); one batched
  matmul of each tile against every ``f2`` pixel of its window (the tile
  grown by ``d``), then the ``|dy|, |dx| <= d`` band is cut out with a
  pad/reshape skew (no gather).
- :func:`correlation_reference`: the formula as written, one static slice and
  channel mean per displacement. Plain and slow; the baseline of
  ``benchmarks/bench_correlation.py`` and a readable statement of the layer.

Low-precision inputs (bfloat16, float16) accumulate in float32 and the result
is cast back to the input dtype.

References:
  Dosovitskiy et al., "FlowNet: Learning Optical Flow with Convolutional
  Networks", ICCV 2015 (the correlation layer); Lv et al., "LCCNet: LiDAR and
  Camera Self-Calibration using Cost Volume Network", CVPRW 2021.
"""

from __future__ import annotations

import operator

import jax
import jax.numpy as jnp

__all__ = ["correlation", "correlation_reference"]


# Query tile of :func:`correlation`. LCCNet's 8x16 map is one tile: all
# position pairs in one batched matmul (10-40x faster than the shift loop on
# CPU); larger maps are tiled, where 8x16 tiles do 4.7x the band's
# multiply-adds against 7.1x for 16x16.
PUBLIC_TILE_HW = (8, 16)


def _check_inputs(
    f1: jax.Array, f2: jax.Array, max_displacement: int
) -> tuple[jax.Array, jax.Array, int]:
    """Validates the arguments; returns them as arrays and ``d`` as an int."""
    d = _as_int(max_displacement, "max_displacement", minimum=0)
    for name, f in (("f1", f1), ("f2", f2)):
        shape = jnp.shape(f)
        if len(shape) != 4:
            raise ValueError(f"{name} must be NHWC (B, H, W, C), got shape {shape} (rank {len(shape)})")
        if not jnp.issubdtype(jnp.result_type(f), jnp.floating):
            raise ValueError(f"{name} must have a floating dtype, got {jnp.result_type(f)}")
        if 0 in shape:
            raise ValueError(f"{name} must have no empty axis, got shape {shape}")
    if jnp.shape(f1) != jnp.shape(f2):
        raise ValueError(f"f1 and f2 must have the same shape, got {jnp.shape(f1)} and {jnp.shape(f2)}")
    if jnp.result_type(f1) != jnp.result_type(f2):
        raise ValueError(
            f"f1 and f2 must have the same dtype, got {jnp.result_type(f1)} and {jnp.result_type(f2)}"
        )
    return jnp.asarray(f1), jnp.asarray(f2), d


def _as_int(value, name: str, *, minimum: int) -> int:
    """``value`` as a Python int >= ``minimum``, else a ValueError naming ``name``."""
    try:
        if isinstance(value, bool):
            raise TypeError
        result = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}") from None
    if result < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {result}")
    return result


def _acc_dtype(dtype) -> jnp.dtype:
    """The dtype sums run in: at least float32."""
    return jnp.promote_types(dtype, jnp.float32)


def _pad_hw(x: jax.Array, pad_h: int, pad_w: int) -> jax.Array:
    """Zero-pads the H and W axes of an NHWC array symmetrically."""
    return jnp.pad(x, ((0, 0), (pad_h, pad_h), (pad_w, pad_w), (0, 0)))


def _band(a: jax.Array, d: int) -> jax.Array:
    """Cuts the relative band ``|offset| <= d`` out of a (query, key) axis pair.

    Args:
      a: ``(..., n, m)`` products of query ``i`` with key ``j``. Either
        ``m == n`` (keys are the queries' own axis: key ``j`` sits at offset
        ``j - i``) or ``m == n + 2d`` (a halo window: key ``j`` sits at offset
        ``j - d - i``).
      d: half-width of the band.

    Returns:
      ``(..., n, 2d+1)`` with ``out[..., i, k]`` the product at offset
      ``k - d``, zero where that key is outside ``a``. Only pad, reshape and
      slice (the "relative shift" skew), so the gradient is as cheap.
    """
    *lead, n, m = a.shape
    pad = [(0, 0)] * len(lead)
    if m == n:
        a = jnp.pad(a, pad + [(0, 0), (d, d)])
    elif m != n + 2 * d:
        raise ValueError(f"_band needs m == n or m == n + 2d, got {a.shape} with d={d}")
    width = n + 2 * d  # a[i, i + k] is the product at offset k - d
    flat = jnp.pad(a.reshape(*lead, n * width), pad + [(0, n)])
    # A row stride of width + 1 moves one key to the right per query.
    return flat.reshape(*lead, n, width + 1)[..., : 2 * d + 1]


def _split_queries(x: jax.Array, axis: int, n_tiles: int, tile: int) -> jax.Array:
    """Zero-pads ``axis`` to ``n_tiles * tile`` and splits it into ``(n_tiles, tile)``."""
    extra = n_tiles * tile - x.shape[axis]
    x = jnp.pad(x, [(0, extra) if i == axis else (0, 0) for i in range(x.ndim)])
    return x.reshape(*x.shape[:axis], n_tiles, tile, *x.shape[axis + 1 :])


def _key_windows(x: jax.Array, axis: int, n_tiles: int, tile: int, d: int) -> jax.Array:
    """Splits ``axis`` into ``(n_tiles, window)`` key windows for query tiles.

    With one tile the window is the whole axis (length ``L``). Otherwise tile
    ``t`` sees keys ``t*tile - d .. (t+1)*tile + d - 1`` (zero outside), a
    window of ``tile + 2d`` built from whole-block reshapes, not a gather.
    """
    if n_tiles == 1:
        return jnp.expand_dims(x, axis)
    length = x.shape[axis]
    window = tile + 2 * d
    n_blocks = -(-window // tile)  # consecutive blocks one window spans
    total = (n_tiles + n_blocks - 1) * tile
    x = jnp.pad(x, [(d, total - length - d) if i == axis else (0, 0) for i in range(x.ndim)])
    pieces = []
    for j in range(n_blocks):
        block = jax.lax.slice_in_dim(x, j * tile, (j + n_tiles) * tile, axis=axis)
        pieces.append(block.reshape(*x.shape[:axis], n_tiles, tile, *x.shape[axis + 1 :]))
    windows = jnp.concatenate(pieces, axis=axis + 1)
    return jax.lax.slice_in_dim(windows, 0, window, axis=axis + 1)


def _correlation_tiled(f1: jax.Array, f2: jax.Array, d: int, tile_hw: tuple[int, int]) -> jax.Array:
    """Blocked all-pairs matmul; inputs already validated."""
    b, h, w, c = f1.shape
    k = 2 * d + 1
    ty, tx = min(tile_hw[0], h), min(tile_hw[1], w)
    ny, nx = -(-h // ty), -(-w // tx)
    queries = _split_queries(_split_queries(f1, 1, ny, ty), 3, nx, tx)  # (B, nY, Ty, nX, Tx, C)
    keys = _key_windows(_key_windows(f2, 1, ny, ty, d), 3, nx, tx, d)  # (B, nY, Wy, nX, Wx, C)
    prods = jnp.einsum(
        "biyjxc,bivjuc->bijyvxu", queries, keys, preferred_element_type=_acc_dtype(f1.dtype)
    )  # (B, nY, nX, Ty, Wy, Tx, Wx)
    by_x = _band(prods, d)  # (B, nY, nX, Ty, Wy, Tx, K [dx])
    by_y = _band(jnp.transpose(by_x, (0, 1, 2, 5, 6, 3, 4)), d)  # (B, nY, nX, Tx, Kx, Ty, Ky)
    out = jnp.transpose(by_y, (0, 1, 5, 2, 3, 6, 4)).reshape(b, ny * ty, nx * tx, k * k)
    return (out[:, :h, :w] * (1.0 / c)).astype(f1.dtype)


def correlation_reference(f1: jax.Array, f2: jax.Array, *, max_displacement: int = 4) -> jax.Array:
    """Cost volume by one static slice and channel mean per displacement (the plain formula).

    Same numbers as :func:`correlation` (to float32 rounding), several times
    slower; kept as the readable reference and the benchmark's baseline.

    Args:
      f1: ``(B, H, W, C)`` features read at ``(y, x)`` (LCCNet: the RGB tower).
      f2: ``(B, H, W, C)`` features read at ``(y + dy, x + dx)`` (the depth tower).
      max_displacement: ``d``, the largest ``|dy|`` and ``|dx|`` in pixels.

    Returns:
      ``(B, H, W, (2d+1)**2)`` cost volume in the input dtype; channel
      ``(dy + d) * (2d + 1) + (dx + d)``.
    """
    f1, f2, d = _check_inputs(f1, f2, max_displacement)
    _, h, w, c = f1.shape
    acc = _acc_dtype(f1.dtype)
    f2p = _pad_hw(f2, d, d)
    planes = []
    for dy in range(2 * d + 1):
        for dx in range(2 * d + 1):
            window = f2p[:, dy : dy + h, dx : dx + w, :]
            planes.append(jnp.sum(f1 * window, axis=-1, dtype=acc))
    out = jnp.stack(planes, axis=-1) * (1.0 / c)
    return out.astype(f1.dtype)


def correlation(f1: jax.Array, f2: jax.Array, *, max_displacement: int = 4) -> jax.Array:
    """Cost volume between two NHWC feature maps (flownet2 correlation).

    Args:
      f1: ``(B, H, W, C)`` floating features read at ``(y, x)`` (LCCNet: the
        RGB tower output).
      f2: ``(B, H, W, C)`` features of the same shape and dtype read at
        ``(y + dy, x + dx)``, zero outside the map (LCCNet: the depth tower).
      max_displacement: ``d >= 0``, the largest ``|dy|`` and ``|dx|`` in pixels
        (LCCNet's released models use 4).

    Returns:
      ``(B, H, W, (2d+1)**2)`` in the input dtype; channel
      ``(dy + d) * (2d + 1) + (dx + d)`` is
      ``(1/C) * sum_c f1[b, y, x, c] * f2[b, y + dy, x + dx, c]``.
      Computed with blocked matmuls over ``PUBLIC_TILE_HW`` query tiles.

    Raises:
      ValueError: if the inputs are not rank 4, differ in shape or dtype, are
        not floating, or ``max_displacement`` is not a non-negative int.
    """
    f1, f2, d = _check_inputs(f1, f2, max_displacement)
    return _correlation_tiled(f1, f2, d, PUBLIC_TILE_HW)
