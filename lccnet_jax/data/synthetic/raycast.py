"""Nearest-hit ray casting against a :class:`Scene` (pure jnp).

All rays of one call share an origin (a sensor centre), so every term that
depends only on the origin and a primitive is a scalar, and each primitive
costs a handful of element-wise operations per ray. The loop over primitives
is unrolled at trace time (the table has a fixed size), which lets XLA fuse
the whole cast into one pass over the rays with a running (distance, id)
minimum; on CPU this is about 15x faster than materialising a
``(rays, primitives)`` distance matrix. The packed result is then
materialised (:func:`materialize`) so that its consumers read it instead of
each recomputing the cast.

Intersections (``t`` is the distance along a unit direction, metres):

- road plane ``z = 0``: ``t = -o_z / d_z`` for downward rays;
- boxes: slab test, hit at the entry distance;
- vertical cylinders: the side (quadratic in x, y, the hit height checked
  against the top ``z1``) and, for the pedestrians, the top cap ``z = z1``.
  Every cylinder stands on the road or a sidewalk (``z0 = 0``), and whatever
  lies below ``z = 0`` is hidden by the road plane, so neither the bottom
  cap nor ``z0`` is tested; poles and trunks are taller than the sensors, so
  their caps are never seen;
- ellipsoids: the quadratic of the unit sphere after scaling by the radii.

A hit counts when ``t > t_min``; inactive primitives are never hit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from lccnet_jax.data.synthetic import scene as scene_lib
from lccnet_jax.data.synthetic.barrier import materialize

NO_HIT = 3.0e30
# The running minimum is over int32 keys: the bits of the (positive) float
# distance with its low 7 mantissa bits replaced by the table index. Positive
# floats order like their bit patterns, so one integer min tracks both the
# nearest distance and its primitive in a single fused pass. The returned
# distance is the key's upper bits plus half a quantum: relative error
# <= 2**-17 (under 1 mm at 120 m).
_ID_BITS = 7
_ID_MASK = (1 << _ID_BITS) - 1
_NO_KEY = 0x7FFFFFFF
assert scene_lib.N_PRIMITIVES <= _ID_MASK + 1
# Cylinders whose top cap a sensor can see: pedestrians (at most 1.92 m, below
# the sensors). Poles are at least 3.5 m tall and trunks end inside crowns.
_CAPPED = frozenset(range(scene_lib.CYL_START + scene_lib.N_POLES + scene_lib.N_TREES, scene_lib.ELL_START))


def fast_rsqrt(x: jax.Array, steps: int = 3) -> jax.Array:
    """``1 / sqrt(x)`` for ``x > 0`` from cheap ops only (bit-trick guess + 3 Newton steps).

    XLA's CPU fusion will not duplicate an expensive op (sqrt, divide) into
    several consumers, so a hardware sqrt per primitive would split the cast
    into one memory pass per primitive. Multiplies and adds fuse freely.
    Relative error: 2e-3 after 1 step, 5e-6 after 2, a few ulps after 3.
    """
    x = jnp.maximum(x, 1e-30)
    i = jax.lax.bitcast_convert_type(x, jnp.int32)
    y = jax.lax.bitcast_convert_type(jnp.int32(0x5F375A86) - (i >> 1), jnp.float32)
    for _ in range(steps):
        y = y * (1.5 - 0.5 * x * y * y)
    return y


def _safe(d: jax.Array) -> jax.Array:
    return jnp.where(jnp.abs(d) < 1e-12, jnp.where(d < 0, -1e-12, 1e-12), d)


def _nearest_keys(scene: scene_lib.Scene, origin: jax.Array, dirs: jax.Array, t_min: float) -> jax.Array:
    """``(R,)`` int32 packed (distance, index) key of each ray's nearest hit."""

    g = scene.geom
    act = scene.active
    dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    ix, iy, iz = 1.0 / _safe(dx), 1.0 / _safe(dy), 1.0 / _safe(dz)
    ox, oy, oz = origin[0], origin[1], origin[2]

    def keep(t, ok, p, best):
        key = (jax.lax.bitcast_convert_type(t, jnp.int32) & ~_ID_MASK) | p
        return jnp.minimum(best, jnp.where(ok & act[p], key, _NO_KEY))

    t_plane = -oz * iz
    state = keep(t_plane, (dz < 0) & (t_plane > t_min), 0, jnp.full(dz.shape, _NO_KEY))
    for p in range(scene_lib.BOX_START, scene_lib.CYL_START):
        ax, bx = (g[p, 0] - ox) * ix, (g[p, 3] - ox) * ix
        ay, by = (g[p, 1] - oy) * iy, (g[p, 4] - oy) * iy
        az, bz = (g[p, 2] - oz) * iz, (g[p, 5] - oz) * iz
        t_near = jnp.maximum(jnp.maximum(jnp.minimum(ax, bx), jnp.minimum(ay, by)), jnp.minimum(az, bz))
        t_far = jnp.minimum(jnp.minimum(jnp.maximum(ax, bx), jnp.maximum(ay, by)), jnp.maximum(az, bz))
        state = keep(t_near, (t_near <= t_far) & (t_near > t_min), p, state)

    a = jnp.maximum(dx * dx + dy * dy, 1e-12)
    inv_a = 1.0 / a
    for p in range(scene_lib.CYL_START, scene_lib.ELL_START):
        cx, cy, r, z1 = g[p, 0] - ox, g[p, 1] - oy, g[p, 2], g[p, 4]
        # Ray origin relative to the axis is (-cx, -cy). The error of the
        # 2-step root is <= 5e-6 * radius (the half chord is at most r).
        # disc = b^2 - a c written as a r^2 - (o x d)^2, which does not cancel
        # catastrophically in float32 for distant, thin cylinders.
        b = -(cx * dx + cy * dy)
        cross = cy * dx - cx * dy
        disc = a * r * r - cross * cross
        disc_pos = jnp.maximum(disc, 1e-30)
        t_side = (-b - disc_pos * fast_rsqrt(disc_pos, 2)) * inv_a
        side_ok = (disc >= 0) & (t_side > t_min) & (oz + t_side * dz <= z1)
        if p in _CAPPED:
            t_top = (z1 - oz) * iz
            hx, hy = t_top * dx - cx, t_top * dy - cy
            top_ok = (oz > z1) & (t_top > t_min) & (hx * hx + hy * hy <= r * r)
            t = jnp.where(side_ok, t_side, jnp.where(top_ok, t_top, NO_HIT))
            state = keep(t, side_ok | top_ok, p, state)
        else:
            state = keep(t_side, side_ok, p, state)

    for p in range(scene_lib.ELL_START, scene_lib.N_PRIMITIVES):
        irx, iry, irz = 1.0 / g[p, 3], 1.0 / g[p, 4], 1.0 / g[p, 5]
        qx, qy, qz = (ox - g[p, 0]) * irx, (oy - g[p, 1]) * iry, (oz - g[p, 2]) * irz
        ex, ey, ez = dx * irx, dy * iry, dz * irz
        a_e = ex * ex + ey * ey + ez * ez
        b = qx * ex + qy * ey + qz * ez
        # b^2 - a (|q|^2 - 1) = a - |q x e|^2 (Lagrange), stable in float32.
        wx, wy, wz = qy * ez - qz * ey, qz * ex - qx * ez, qx * ey - qy * ex
        disc = a_e - (wx * wx + wy * wy + wz * wz)
        disc_pos = jnp.maximum(disc, 1e-30)
        inv_sqrt_a = fast_rsqrt(a_e)
        t = (-b - disc_pos * fast_rsqrt(disc_pos)) * (inv_sqrt_a * inv_sqrt_a)
        state = keep(t, (disc >= 0) & (t > t_min), p, state)

    return state


def cast_rays(scene: scene_lib.Scene, origin: jax.Array, dirs: jax.Array, *, t_min: float = 1e-3):
    """Nearest hit of each ray.

    Args:
      scene: one (unbatched) scene.
      origin: ``(3,)`` world-frame ray origin, metres.
      dirs: ``(R, 3)`` unit directions, world frame.
      t_min: hits closer than this are ignored, metres.

    Returns:
      ``t`` ``(R,)`` float32 distance to the nearest hit (``NO_HIT`` where
      none) and ``prim_id`` ``(R,)`` int32 (table index + 1; 0 where none).
    """
    keys = materialize(_nearest_keys(scene, origin, dirs, t_min))
    prim_id = jnp.where(keys == _NO_KEY, 0, (keys & _ID_MASK) + 1)
    t = jax.lax.bitcast_convert_type((keys & ~_ID_MASK) | (_ID_MASK + 1) // 2, jnp.float32)
    return jnp.where(prim_id > 0, t, NO_HIT), prim_id


def occluded(scene: scene_lib.Scene, points, direction: jax.Array, *, t_min: float = 0.02) -> jax.Array:
    """Whether anything lies between each point and infinity along one direction.

    The shadow test towards the sun: origins differ per ray but the direction
    is shared, so the direction terms are scalars. Sidewalk slabs and the road
    plane are not tested (nothing stands under them).

    Args:
      scene: one scene.
      points: ``(x, y, z)`` world-frame ray origins, each ``(R,)``, metres.
      direction: ``(3,)`` unit direction with a positive z component.
      t_min: hits nearer than this are ignored (self-shadowing), metres.

    Returns:
      ``(R,)`` bool, True where the ray hits an active primitive.
    """
    g = scene.geom
    act = scene.active
    x, y, z = points
    dx, dy, dz = direction[0], direction[1], direction[2]
    ix, iy, iz = 1.0 / _safe(dx), 1.0 / _safe(dy), 1.0 / _safe(dz)
    ox, oy, oz = x * ix, y * iy, z * iz
    blocked = jnp.zeros(x.shape, bool)
    for p in range(scene_lib.BOX_START + 2, scene_lib.CYL_START):
        ax, bx = g[p, 0] * ix - ox, g[p, 3] * ix - ox
        ay, by = g[p, 1] * iy - oy, g[p, 4] * iy - oy
        az, bz = g[p, 2] * iz - oz, g[p, 5] * iz - oz
        t_near = jnp.maximum(jnp.maximum(jnp.minimum(ax, bx), jnp.minimum(ay, by)), jnp.minimum(az, bz))
        t_far = jnp.minimum(jnp.minimum(jnp.maximum(ax, bx), jnp.maximum(ay, by)), jnp.maximum(az, bz))
        blocked = blocked | (act[p] & (t_near <= t_far) & (t_far > t_min))

    a = jnp.maximum(dx * dx + dy * dy, 1e-12)
    inv_a = 1.0 / a
    b_ray = x * dx + y * dy
    for p in range(scene_lib.CYL_START, scene_lib.ELL_START):
        cx, cy, r, z1 = g[p, 0], g[p, 1], g[p, 2], g[p, 4]
        rx, ry = x - cx, y - cy
        b = b_ray - (cx * dx + cy * dy)
        cross = rx * dy - ry * dx
        disc = a * r * r - cross * cross
        disc_pos = jnp.maximum(disc, 1e-30)
        half = disc_pos * fast_rsqrt(disc_pos, 1) * inv_a
        t_exit = jnp.minimum(-b * inv_a + half, (z1 - z) * iz)
        t_enter = jnp.maximum(-b * inv_a - half, t_min)
        blocked = blocked | (act[p] & (disc >= 0) & (t_enter <= t_exit))

    for p in range(scene_lib.ELL_START, scene_lib.N_PRIMITIVES):
        irx, iry, irz = 1.0 / g[p, 3], 1.0 / g[p, 4], 1.0 / g[p, 5]
        ex, ey, ez = dx * irx, dy * iry, dz * irz
        a_e = ex * ex + ey * ey + ez * ez
        inv_ae = 1.0 / a_e
        qx, qy, qz = x * irx - g[p, 0] * irx, y * iry - g[p, 1] * iry, z * irz - g[p, 2] * irz
        b = qx * ex + qy * ey + qz * ez
        wx, wy, wz = qy * ez - qz * ey, qz * ex - qx * ez, qx * ey - qy * ex
        disc = a_e - (wx * wx + wy * wy + wz * wz)
        disc_pos = jnp.maximum(disc, 1e-30)
        t_exit = (-b + disc_pos * fast_rsqrt(disc_pos, 1)) * inv_ae
        blocked = blocked | (act[p] & (disc >= 0) & (t_exit > t_min))
    return blocked


def category_of(prim_id: jax.Array) -> jax.Array:
    """``(R,)`` int32 category of each primitive id (``scene.SKY`` for 0), without a gather."""
    table = scene_lib.category_of_id()
    starts = [i for i in range(1, table.shape[0]) if table[i] != table[i - 1]]
    cat = jnp.full(prim_id.shape, int(table[0]), jnp.int32)
    for i in starts:
        cat = jnp.where(prim_id >= i, int(table[i]), cat)
    return cat


def gather_rows(table: jax.Array, prim_id: jax.Array) -> list[jax.Array]:
    """Per-ray values of a per-primitive table, one ``(R,)`` array per column.

    Args:
      table: ``(P,)`` or ``(P, C)`` per-primitive values.
      prim_id: ``(R,)`` int32 ids (0 = none, gives row 0).

    Returns:
      ``C`` arrays of shape ``(R,)`` (one for a 1-D table). Column-wise
      gathers are about twice as fast as one ``(R, C)`` gather on CPU and
      keep later arithmetic on ``(R,)`` arrays.
    """
    idx = jnp.maximum(prim_id - 1, 0)
    if table.ndim == 1:
        return [table[idx]]
    return [table[:, c][idx] for c in range(table.shape[1])]


def surface_normals(scene: scene_lib.Scene, prim_id: jax.Array, points, *, geom_rows=None):
    """Outward unit normals at hit points.

    Args:
      scene: one scene.
      prim_id: ``(R,)`` int32 primitive ids from :func:`cast_rays` (0 = none).
      points: ``(x, y, z)`` world-frame hit coordinates, each ``(R,)``, metres.
      geom_rows: ``gather_rows(scene.geom, prim_id)`` if already gathered.

    Returns:
      ``(nx, ny, nz)``, each ``(R,)`` float32 (``+z`` where there is no hit).
    """
    x, y, z = points
    g = gather_rows(scene.geom, prim_id) if geom_rows is None else geom_rows
    idx = prim_id - 1
    is_box = (idx >= scene_lib.BOX_START) & (idx < scene_lib.CYL_START)
    is_cyl = (idx >= scene_lib.CYL_START) & (idx < scene_lib.ELL_START)
    is_ell = idx >= scene_lib.ELL_START

    # Box: the axis of the nearest face (no division, so it fuses cheaply).
    gap = [jnp.minimum(jnp.abs(v - g[i]), jnp.abs(v - g[i + 3])) for i, v in enumerate((x, y, z))]
    on_x = (gap[0] <= gap[1]) & (gap[0] <= gap[2])
    on_y = ~on_x & (gap[1] <= gap[2])
    on_z = ~on_x & ~on_y
    box = [jnp.where(m, jnp.where(v > 0.5 * (g[i] + g[i + 3]), 1.0, -1.0), 0.0)
           for i, (m, v) in enumerate(zip((on_x, on_y, on_z), (x, y, z)))]

    # Cylinder: radial on the side, +z on the top cap.
    rx, ry = x - g[0], y - g[1]
    rho2 = jnp.maximum(rx * rx + ry * ry, 1e-12)
    inv_rho = fast_rsqrt(rho2)
    on_top = jnp.abs(z - g[4]) < jnp.abs(rho2 * inv_rho - g[2])
    cyl = [jnp.where(on_top, 0.0, rx * inv_rho), jnp.where(on_top, 0.0, ry * inv_rho), jnp.where(on_top, 1.0, 0.0)]

    # Ellipsoid: gradient of the implicit function.
    e = [(v - g[i]) / jnp.maximum(g[i + 3], 1e-6) ** 2 for i, v in enumerate((x, y, z))]
    inv_e = fast_rsqrt(jnp.maximum(e[0] * e[0] + e[1] * e[1] + e[2] * e[2], 1e-18))
    ell = [v * inv_e for v in e]

    up = (0.0, 0.0, 1.0)
    return tuple(
        jnp.where(is_box, b, jnp.where(is_cyl, c, jnp.where(is_ell, el, u)))
        for b, c, el, u in zip(box, cyl, ell, up)
    )
