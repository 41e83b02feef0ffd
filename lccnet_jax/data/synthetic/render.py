"""Both sensors of one synthetic scene, as one pure jnp function.

:func:`render_scene` maps a PRNG key to fixed-shape arrays (vmappable over
keys); :func:`render_seed` does the same from an integer seed. The camera is
KITTI cam2 (intrinsics scaled to ``config.image_hw``), the LiDAR a 64-beam
spinning scanner, mounted by KITTI's ``T_cam2_velo``. Both cast rays against
the same primitives from their own centres, so occlusions agree.

Output dict (``H, W = config.image_hw``, ``R = config.num_rays``):

- ``image`` ``(H, W, 3)`` uint8 RGB.
- ``pixel_id`` ``(H, W)`` int32 primitive id seen by each pixel (0 = sky).
- ``pixel_depth`` ``(H, W)`` float32 camera-frame z of the surface, metres
  (0 = sky).
- ``lidar_points`` ``(R, 3)`` float32 LiDAR-frame points with range noise,
  metres (0 where there is no return).
- ``lidar_range_clean`` ``(R,)`` float32 noise-free range, metres (0 = no hit).
- ``lidar_reflectance`` ``(R,)`` float32 in [0, 1] (0 where no return).
- ``lidar_id`` ``(R,)`` int32 primitive id of each ray's hit (0 = none).
- ``lidar_hit`` ``(R,)`` bool: a return (hit, ``min_range_m <= range <=
  max_range_m``, not dropped out).
- ``lidar_valid`` ``(R,)`` bool: ``lidar_hit`` and outside the ego box
  ``|x| <= 3 and |y| <= 3`` (the points a :class:`Frame` keeps).
- ``scene``: the :class:`Scene` (geometry for tests and inspection).

Rays are ordered beam-major like a KITTI scan: beam 0 is the top beam, and
within a beam the azimuth rises from -180 deg.

Camera model: one ray per pixel centre, Lambertian shading with cast shadows
towards the sun, sky gradient with clouds, a 3x3 binomial blur (optics), then
triangular sensor noise of ``config.image_noise`` grey levels. LiDAR model:
range noise N(0, ``config.range_noise_m``) along the beam, returns only
within ``[min_range_m, max_range_m]``, dropouts (half of the echoes from
glass, 0.5 % elsewhere), reflectance from the material (brightness, category,
incidence; lane markings, plates and signs retro-reflective) plus N(0, 0.02).

Performance on XLA's CPU backend hinges on a few materialisation points
(:mod:`lccnet_jax.data.synthetic.barrier`): the ray-cast keys, the shadow
mask, the gathered per-primitive attributes and normals, and the packed
colours are each computed once into a buffer; everything between them is one
vectorised element-wise pass.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from lccnet_jax.data.kitti import EGO_HALF_EXTENT_M
from lccnet_jax.data.synthetic import raycast, shading
from lccnet_jax.data.synthetic import scene as scene_lib
from lccnet_jax.data.synthetic.barrier import materialize_many
from lccnet_jax.data.synthetic.config import SyntheticConfig
from lccnet_jax.geometry import se3_inverse

_GLASS_DROPOUT = 0.5
_DROPOUT = 0.005
_REFLECTANCE_NOISE = 0.02


def camera_rays(config: SyntheticConfig) -> jax.Array:
    """``(H * W, 3)`` float32 unit camera-frame directions through pixel centres, row-major."""
    H, W = config.image_hw
    K = config.K
    u = (jnp.arange(W, dtype=jnp.float32) + 0.5 - K[0, 2]) / K[0, 0]
    v = (jnp.arange(H, dtype=jnp.float32) + 0.5 - K[1, 2]) / K[1, 1]
    d = jnp.stack(jnp.broadcast_arrays(u[None, :], v[:, None], jnp.ones((1, 1), jnp.float32)), axis=-1)
    d = d.reshape(-1, 3)
    return d * raycast.fast_rsqrt(jnp.sum(d * d, axis=-1, keepdims=True))


def lidar_rays(config: SyntheticConfig) -> jax.Array:
    """``(num_rays, 3)`` float32 unit LiDAR-frame beam directions, beam-major."""
    el = jnp.asarray(config.beam_elevations_rad(), jnp.float32)[:, None]
    az = jnp.asarray(config.azimuths_rad(), jnp.float32)[None, :]
    d = jnp.stack(jnp.broadcast_arrays(jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)), axis=-1)
    return d.reshape(-1, 3)


def _rotate(R, d):
    """``R @ d`` for ``(N, 3)`` directions, as three ``(N,)`` arrays."""
    return tuple(R[i, 0] * d[:, 0] + R[i, 1] * d[:, 1] + R[i, 2] * d[:, 2] for i in range(3))


def _surface(scene, origin, dirs, *, materialize_gathers):
    """Cast, then hit points, the hit primitives' geometry and normals, as ``(R,)`` arrays.

    Gathered values and normals are materialised where ``materialize_gathers``:
    fused into the shading they would pull their gathers in with them, and a
    loop fusion that gathers is not vectorised on CPU.
    """
    t, pid = raycast.cast_rays(scene, origin, jnp.stack(dirs, axis=-1))
    hit = pid > 0
    t = jnp.where(hit, t, 0.0)
    points = tuple(origin[i] + t * dirs[i] for i in range(3))
    geom_rows = raycast.gather_rows(scene.geom, pid)
    if materialize_gathers:
        geom_rows = materialize_many(geom_rows)
    normals = raycast.surface_normals(scene, pid, points, geom_rows=geom_rows)
    if materialize_gathers:
        normals = tuple(materialize_many(normals))
    return t, pid, hit, points, geom_rows, normals


_LEVELS = 1023.0


def _pack_rgb(rgb):
    """Three [0, 1] channels -> one int32 (10 bits each), computed in one pass."""
    q = [jnp.round(jnp.clip(c, 0.0, 1.0) * _LEVELS).astype(jnp.int32) for c in rgb]
    return q[0] | (q[1] << 10) | (q[2] << 20)


def _unpack_channel(packed, c):
    return ((packed >> (10 * c)) & 1023).astype(jnp.float32) * (1.0 / _LEVELS)


def _blur3(ch: jax.Array) -> jax.Array:
    """Separable [1, 2, 1] / 4 blur of an ``(H, W)`` image with edge padding."""
    p = jnp.pad(ch, ((1, 1), (0, 0)), mode="edge")
    ch = 0.25 * p[:-2] + 0.5 * p[1:-1] + 0.25 * p[2:]
    p = jnp.pad(ch, ((0, 0), (1, 1)), mode="edge")
    return 0.25 * p[:, :-2] + 0.5 * p[:, 1:-1] + 0.25 * p[:, 2:]


def _render_camera(key, scene, config):
    H, W = config.image_hw
    T_lidar_cam = jnp.asarray(np.linalg.inv(config.T_cam_lidar), jnp.float32)
    T_world_cam = scene.T_world_lidar @ T_lidar_cam @ se3_inverse(scene.rig_delta)
    d_cam = camera_rays(config)
    dirs = _rotate(T_world_cam[:3, :3], d_cam)
    origin = T_world_cam[:3, 3]
    t, pid, hit, points, geom_rows, normals = _surface(scene, origin, dirs, materialize_gathers=True)
    footprint = jnp.maximum(t, 0.1) / float(config.K[0, 0])
    albedo, _, _ = shading.surface_albedo(scene, pid, points, normals, footprint, geom_rows=geom_rows)
    lifted = tuple(p + 0.01 * n for p, n in zip(points, normals))
    # Its own pass: fused into the shading below it would not vectorise.
    lit = ~raycast.materialize(raycast.occluded(scene, lifted, scene.sun_dir))
    radiance = shading.shade(scene, albedo, normals, t, lit)
    sky = shading.sky_color(scene, dirs)
    packed = raycast.materialize(_pack_rgb(tuple(jnp.where(hit, r, s) for r, s in zip(radiance, sky))))
    packed = packed.reshape(H, W)
    # Sensor noise: triangular ((u1 + u2) / 2 - 1/2 has variance 1/24), with
    # the standard deviation config.image_noise grey levels.
    noise_seed = jax.random.bits(key, (), jnp.uint32)
    rows = jnp.arange(H, dtype=jnp.int32)[:, None]
    cols = jnp.arange(W, dtype=jnp.int32)[None, :]
    sigma = config.image_noise / 255.0 * np.sqrt(24.0)
    channels = []
    for c in range(3):
        u1 = shading.hash_cells(noise_seed, rows, cols, jnp.int32(2 * c))
        u2 = shading.hash_cells(noise_seed, rows, cols, jnp.int32(2 * c + 1))
        value = _blur3(_unpack_channel(packed, c)) + sigma * (0.5 * (u1 + u2) - 0.5)
        channels.append(jnp.round(jnp.clip(value, 0.0, 1.0) * 255.0).astype(jnp.uint8))
    image = jnp.stack(channels, axis=-1)
    depth = (t * d_cam[:, 2]).reshape(H, W)
    return image, pid.reshape(H, W), depth


def _render_lidar(key, scene, config):
    k_range, k_drop, k_refl = jax.random.split(key, 3)
    d_lidar = lidar_rays(config)
    dirs = _rotate(scene.T_world_lidar[:3, :3], d_lidar)
    origin = scene.T_world_lidar[:3, 3]
    # Without the barriers XLA keeps this (144k-ray) shading vectorised anyway.
    t, pid, hit, points, geom_rows, normals = _surface(scene, origin, dirs, materialize_gathers=False)
    albedo, glass, retro = shading.surface_albedo(
        scene, pid, points, normals, jnp.full_like(t, 0.01), geom_rows=geom_rows, materialize_gathers=False
    )
    cos_inc = normals[0] * dirs[0] + normals[1] * dirs[1] + normals[2] * dirs[2]
    reflect = shading.lidar_intensity(pid, albedo, glass, retro, cos_inc)
    # One materialised value carries both the intensity and the glass flag.
    packed = raycast.materialize(reflect + 2.0 * glass)
    glass = packed >= 2.0
    reflect = packed - 2.0 * glass
    reflect = jnp.clip(reflect + _REFLECTANCE_NOISE * jax.random.normal(k_refl, t.shape), 0.0, 1.0)
    drop = jax.random.uniform(k_drop, t.shape) < jnp.where(glass, _GLASS_DROPOUT, _DROPOUT)
    ret = hit & (t >= config.min_range_m) & (t <= config.max_range_m) & ~drop
    r_noisy = t + config.range_noise_m * jax.random.normal(k_range, t.shape)
    points = jnp.where(ret[:, None], r_noisy[:, None] * d_lidar, 0.0)
    ego = (jnp.abs(points[:, 0]) <= EGO_HALF_EXTENT_M) & (jnp.abs(points[:, 1]) <= EGO_HALF_EXTENT_M)
    return {
        "lidar_points": points,
        "lidar_range_clean": t,
        "lidar_reflectance": jnp.where(ret, reflect, 0.0),
        "lidar_id": pid,
        "lidar_hit": ret,
        "lidar_valid": ret & ~ego,
    }


def _render_one(key: jax.Array, config: SyntheticConfig) -> dict:
    k_scene, k_cam, k_lidar = jax.random.split(key, 3)
    scene = scene_lib.sample_scene(k_scene, lidar_height_m=config.lidar_height_m, variation=config.scene_variation)
    image, pixel_id, depth = _render_camera(k_cam, scene, config)
    out = {"image": image, "pixel_id": pixel_id, "pixel_depth": depth}
    out.update(_render_lidar(k_lidar, scene, config))
    out["scene"] = scene
    return out


@functools.lru_cache(maxsize=16)
def _renderer(config: SyntheticConfig):
    """``key_data -> outputs`` for one config, batched by a loop over scenes.

    Under ``vmap`` the scenes of a batch are rendered one after the other
    (``lax.map``): each scene already has hundreds of thousands of rays to
    vectorise over, and a loop keeps every per-scene constant a scalar,
    which runs about 3x faster on CPU than XLA's batched form.
    """

    @jax.custom_batching.custom_vmap
    def run(key_data):
        return _render_one(jax.random.wrap_key_data(key_data), config)

    @run.def_vmap
    def _run_batched(axis_size, in_batched, key_data):
        del axis_size
        if not in_batched[0]:
            out = run(key_data)
            return out, jax.tree.map(lambda _: False, out)
        out = jax.lax.map(run, key_data)
        return out, jax.tree.map(lambda _: True, out)

    return run


def render_scene(key: jax.Array, *, config: SyntheticConfig) -> dict:
    """Samples a scene from ``key`` and renders the camera image and the LiDAR scan.

    Pure and deterministic: the same key gives bit-identical outputs on the
    same backend, alone or inside a ``vmap`` (which renders the batch with a
    loop over scenes). Jit with ``config`` static.

    Args:
      key: a JAX PRNG key (typed, e.g. ``jax.random.key(0)``).
      config: static generator options.

    Returns:
      The dict described in the module docstring.
    """
    return _renderer(config)(jax.random.key_data(key))


def render_seed(seed: jax.Array, *, config: SyntheticConfig) -> dict:
    """:func:`render_scene` with ``key = jax.random.key(seed)`` (``seed`` an int32 scalar)."""
    return render_scene(jax.random.key(seed), config=config)
