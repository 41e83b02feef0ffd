"""Procedural materials, Lambertian shading, sky and LiDAR intensity (pure jnp).

Textures are functions of the world-frame hit point, so the camera and the
LiDAR see the same material at the same place (a lane marking is bright in
the image and in the reflectance). Random texture values come from an
integer hash of lattice cells (bit-exact, no RNG state); each point makes one
smooth-noise lookup and one cell hash, at coordinates chosen by its
category, since every category's texture is evaluated for every ray. Features
thinner than a pixel fade out with the pixel footprint (``t / fx`` metres)
instead of aliasing.

Colours are albedos in [0, 1] in display space; the radiance is
``albedo * (ambient * (0.75 + 0.25 n_z) + sun * lit * max(n . s, 0))`` with
``lit`` the cast-shadow test, a light distance haze, and the scene exposure.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from lccnet_jax.data.synthetic import scene as S
from lccnet_jax.data.synthetic.barrier import materialize_many
from lccnet_jax.data.synthetic.raycast import category_of, gather_rows

# Odd multipliers that spread lattice coordinates over 32 bits before mixing.
_AXIS_PRIMES = (0x8DA6B343, 0xD8163841, 0xCB1AB31F)


def _mix32(x: jax.Array) -> jax.Array:
    """The 'lowbias32' integer hash (uint32 -> uint32)."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def hash_cells(seed: jax.Array, *cells: jax.Array) -> jax.Array:
    """Uniform [0, 1) float32 value per integer lattice cell (up to 3 coordinates, broadcast)."""
    h = jnp.asarray(seed, jnp.uint32)
    for c, prime in zip(cells, _AXIS_PRIMES, strict=False):
        h = h ^ (c.astype(jnp.int32).astype(jnp.uint32) * jnp.uint32(prime))
    return (_mix32(h) >> 8).astype(jnp.float32) * (1.0 / 16777216.0)


def value_noise2(seed, x, y):
    """Smooth 2-D value noise in [0, 1) with unit cells."""
    ix, iy = jnp.floor(x), jnp.floor(y)
    fx, fy = x - ix, y - iy
    ux, uy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    h = lambda a, b: hash_cells(seed, ix + a, iy + b)
    top = h(0, 0) + ux * (h(1, 0) - h(0, 0))
    bot = h(0, 1) + ux * (h(1, 1) - h(0, 1))
    return top + uy * (bot - top)


def _pseudo_angle(dx, dy):
    """A cheap stand-in for ``atan2(dy, dx)``: continuous, monotonic, in (-pi, pi].

    The 'diamond angle' scaled by pi / 2 (exact at multiples of 45 deg); XLA's
    CPU atan2 is not vectorised and costs as much as a ray cast.
    """
    a = dy / jnp.maximum(jnp.abs(dx) + jnp.abs(dy), 1e-12)
    return (0.5 * jnp.pi) * jnp.where(dx >= 0, a, jnp.where(dy >= 0, 2.0 - a, -2.0 - a))


def _frac(x):
    return x - jnp.floor(x)


def _where(mask, a, b):
    """Per-channel select between colours given as 3-tuples (arrays or floats)."""
    return tuple(jnp.where(mask, ai, bi) for ai, bi in zip(a, b))


def _scale(a, s):
    return tuple(ai * s for ai in a)


def _lerp(a, b, w):
    return tuple(ai + w * (bi - ai) for ai, bi in zip(a, b))


class _Hit(NamedTuple):
    """What every material function reads at the hit points, each ``(R,)`` unless noted.

    ``g``, ``c1``, ``c2``, ``prm``: the hit primitive's rows of ``scene.geom``,
    ``scene.color``, ``scene.color2`` and ``scene.params`` (tuples of columns).
    ``ay = |y|``; ``half_w``: the road's half width (scalar); ``rel = ay -
    half_w``, the distance from the curb line; ``inv_fp``: pixels per metre.
    """

    cat: jax.Array
    x: jax.Array
    y: jax.Array
    z: jax.Array
    nx: jax.Array
    ny: jax.Array
    nz: jax.Array
    inv_fp: jax.Array
    ay: jax.Array
    half_w: jax.Array
    rel: jax.Array
    g: tuple
    c1: tuple
    c2: tuple
    prm: tuple
    seed: jax.Array
    cell_seed: jax.Array


class _Facade(NamedTuple):
    """Building facade coordinates: along-facade ``s``, window column and floor (also used for the shared lookups)."""

    facade: jax.Array
    roof: jax.Array
    s: jax.Array
    inv_sp: jax.Array
    col: jax.Array
    sf: jax.Array
    floor_i: jax.Array
    zf: jax.Array
    angle: jax.Array


def _fade(h: _Hit, width):
    """1 where a feature of ``width`` metres covers more than 1.5 px, 0 below 0.5 px."""
    return jnp.clip(width * h.inv_fp - 0.5, 0.0, 1.0)


def _hit(scene: S.Scene, prim_id, points, normals, footprint, geom_rows, materialize_gathers) -> _Hit:
    cat = category_of(prim_id)
    g = gather_rows(scene.geom, prim_id) if geom_rows is None else geom_rows
    rows = gather_rows(scene.color, prim_id) + gather_rows(scene.color2, prim_id) + gather_rows(scene.params, prim_id)
    if materialize_gathers:
        rows = materialize_many(rows)
    cell_seed = scene.texture_seed + jnp.maximum(prim_id, 0).astype(jnp.uint32)
    x, y, z = points
    nx, ny, nz = normals
    inv_fp = 1.0 / footprint
    ay = jnp.abs(y)
    half_w = scene.road[0]
    return _Hit(cat=cat, x=x, y=y, z=z, nx=nx, ny=ny, nz=nz, inv_fp=inv_fp, ay=ay, half_w=half_w, rel=ay - half_w,
                g=g, c1=rows[0:3], c2=rows[3:6], prm=rows[6:12], seed=scene.texture_seed, cell_seed=cell_seed)


def _facade_coordinates(h: _Hit) -> _Facade:
    facade = jnp.abs(h.ny) > 0.5
    roof = h.nz > 0.5
    s = jnp.where(facade, h.x - h.g[0], h.y)
    fh, spacing = h.prm[0], h.prm[1]
    inv_sp = 1.0 / spacing
    col = jnp.floor(s * inv_sp)
    sf = s * inv_sp - col
    floor_i = jnp.floor(h.z / fh)
    zf = h.z - floor_i * fh
    angle = _pseudo_angle(h.x - h.g[0], h.y - h.g[1])
    return _Facade(facade=facade, roof=roof, s=s, inv_sp=inv_sp, col=col, sf=sf, floor_i=floor_i, zf=zf, angle=angle)


def _texture_lookups(h: _Hit, f: _Facade):
    """One smooth noise and one cell hash per point, at category-specific coordinates.

    Computing each category's own noise everywhere would cost as much again
    as the ray cast.
    """
    x, y, z, g, is_ = h.x, h.y, h.z, h.g, (lambda k: h.cat == k)
    noise_u = jnp.where(is_(S.ROAD), 0.5 * x, jnp.where(is_(S.SIDEWALK), x, jnp.where(is_(S.BUILDING), f.s / 3.0,
              jnp.where(is_(S.POLE), 2.0 * z, jnp.where(is_(S.TRUNK), 4.0 * f.angle, f.angle * g[3] / 0.3)))))
    noise_v = jnp.where(is_(S.ROAD), 0.5 * y, jnp.where(is_(S.SIDEWALK), y + z, jnp.where(is_(S.BUILDING), z / 3.0,
              jnp.where(is_(S.POLE), x, jnp.where(is_(S.TRUNK), 3.0 * z, z / 0.3)))))
    noise = value_noise2(h.seed, noise_u, noise_v)
    cell_u = jnp.where(is_(S.ROAD), jnp.floor(x / 0.15), jnp.where(is_(S.SIDEWALK), jnp.floor(x / 0.5), f.col))
    cell_v = jnp.where(is_(S.ROAD), jnp.floor(y / 0.15), jnp.where(is_(S.SIDEWALK), jnp.floor(h.rel / 0.5), f.floor_i))
    return noise, hash_cells(h.cell_seed, cell_u, cell_v)


def _road_albedo(scene: S.Scene, h: _Hit, noise, cell):
    """Road plane: asphalt, patches, markings, dark ground under cars. Returns ``(albedo, retro-reflective)``."""
    x, y, ay, half_w, road = h.x, h.y, h.ay, h.half_w, scene.road
    grain = (0.85 + 0.3 * noise) * (1.0 + 0.12 * _fade(h, 0.15) * (cell - 0.5))
    grain = grain * jnp.where(value_noise2(h.seed + 5, x / 7.0, y / 7.0) > 0.72, 0.85, 1.0)
    asphalt = _scale(tuple(scene.asphalt[i] for i in range(3)), grain)
    style = road[4]
    dash = (style == 1) | ((style == 0) & (_frac((x + road[5]) / 9.0) < 1.0 / 3.0))
    centre = (ay < 0.06) & dash & (style < 2)
    edge = jnp.abs(ay - (half_w - 0.35)) < 0.07
    zebra = (road[7] > 0) & (jnp.abs(x - road[6]) < 1.6) & (ay < half_w - 0.6) & (_frac(y) < 0.5)
    marking = (centre | edge) * _fade(h, 0.12) + zebra * _fade(h, 0.5)
    road_alb = _lerp(asphalt, (0.85, 0.85, 0.8), marking)
    under = jnp.zeros(x.shape, bool)
    for k in range(S._CARBODY0, S._CABIN0):
        b = scene.geom[k]
        under = under | (scene.active[k] & (x >= b[0] - 0.1) & (x <= b[3] + 0.1) & (y >= b[1] - 0.1) & (y <= b[4] + 0.1))
    return _scale(road_alb, jnp.where(under, 0.45, 1.0)), marking > 0.5


def _sidewalk_albedo(h: _Hit, noise, cell, leaf):
    """Sidewalk slab: curb stones, paving tiles, yard behind the facades; a grass verge where ``params[3]`` is 1."""
    rel = h.rel
    grout = (_frac(h.x / 0.5) < 0.08) | (_frac(rel / 0.5) < 0.08)
    aniso_fade = jnp.clip(0.04 * h.inv_fp * jnp.maximum(jnp.abs(h.nz), 0.05) - 0.5, 0.0, 1.0)
    tile = _scale(h.c1, (0.9 + 0.2 * cell) * (1.0 - 0.3 * grout * aniso_fade))
    curb_alb = _scale(h.c2, 0.95 + 0.1 * noise)
    yard = _scale((0.33, 0.38, 0.22), 0.75 + 0.5 * noise)
    sw_alb = _where((rel < 0.22) | (h.nz < 0.5), curb_alb, tile)
    sw_alb = _where(rel > h.prm[1] - h.half_w + 1.2, yard, sw_alb)
    grass = _scale((0.30, 0.36, 0.17), 0.6 * leaf + 0.2)
    return _where(h.prm[3] > 0.5, grass, sw_alb)


def _foliage(h: _Hit, noise):
    """Leaf texture factor (about 0.1-2): clumps at 0.3 m, leaves at 0.08 m (faded below a pixel), dark gaps.

    Coordinates ``(x + y, z + (x - y) / 2)`` vary in two directions on every
    vertical face and on the tops, so one lookup serves hedges, tree lines,
    crowns and grass.
    """
    u = h.x + h.y
    v = h.z + 0.5 * (h.x - h.y)
    clumps = value_noise2(h.seed + 11, u / 0.3, v / 0.3)
    leaves = hash_cells(h.cell_seed + 13, jnp.floor(u / 0.08), jnp.floor(v / 0.08))
    leaf = (0.45 + 0.8 * clumps) * (1.0 + 1.2 * _fade(h, 0.08) * (leaves - 0.5)) * (0.8 + 0.4 * noise)
    return jnp.where(clumps < 0.25, 0.35 * leaf, leaf)


def _building_albedo(h: _Hit, f: _Facade, noise, cell, leaf):
    """Buildings: windows with frames on the street facades, wall styles, plinth; vegetation facades
    (wall style ``FOLIAGE_STYLE``) are foliage. Returns ``(albedo, glass)``."""
    z, facade = h.z, f.facade
    fh, _, wfrac, wh, shop, wstyle = h.prm
    foliage = wstyle > S.FOLIAGE_STYLE - 0.5
    upper = facade & (f.floor_i >= 1) & (z < h.g[5] - 0.6) & ~foliage
    dsf = jnp.abs(f.sf - 0.5)
    window = upper & (dsf < 0.5 * wfrac) & (f.zf > 0.9) & (f.zf < 0.9 + wh)
    frame = upper & (dsf < 0.5 * wfrac + 0.08 * f.inv_sp) & (f.zf > 0.82) & (f.zf < 0.98 + wh) & ~window
    shopfront = facade & (shop > 0.5) & (z > 0.45) & (z < jnp.minimum(2.7, fh - 0.3)) & (dsf < 0.42) & ~foliage
    glass_alb = _where(cell > 0.82, (0.42, 0.47, 0.55), _scale((0.09, 0.11, 0.15), 0.6 + 1.2 * cell))
    plaster = 0.93 + 0.14 * noise
    row = jnp.floor(z / 0.3)
    stagger = f.s / 0.6 + 0.5 * jnp.mod(row, 2.0)
    mortar = (_frac(z / 0.3) < 0.1) | (_frac(stagger) < 0.05)
    blocks = (0.88 + 0.24 * hash_cells(h.cell_seed + 7, jnp.floor(stagger), row)) * (1.0 - 0.25 * mortar * _fade(h, 0.03))
    panels = jnp.where((f.zf < 0.25) | (f.sf < 0.02), 0.8, 1.0)
    wall = jnp.where(wstyle < 0.5, plaster, jnp.where(wstyle < 1.5, blocks, panels))
    wall = jnp.where(facade, wall, 0.95 * plaster) * jnp.where(z < 0.5, 0.65, 1.0)
    wall = jnp.where(foliage, leaf, wall)
    bld = _where(frame, h.c2, _scale(h.c1, wall))
    bld_glass = window | shopfront
    bld = _where(bld_glass, glass_alb, bld)
    return _where(f.roof & ~foliage, (0.3, 0.3, 0.32), bld), bld_glass


def _car_body_albedo(h: _Hit):
    """Car bodies: wheels, sills, bumpers, plate, lights, grille.

    Returns ``(albedo, plate, lamp, side, dyc)``: the retro-reflective parts,
    the side faces and ``|y - y_centre|``, which the cabin shares.
    """
    x, y, z = h.x, h.y, h.z
    heading, xc, yc, length, width, body_top = h.prm
    side = jnp.abs(h.ny) > 0.5
    endf = jnp.abs(h.nx) > 0.5
    sx = jnp.sign(x - xc)
    wheel_x = xc + sx * (0.5 * length - 0.85)
    wr2 = (x - wheel_x) ** 2 + (z - 0.33) ** 2
    front = sx == heading
    dyc = jnp.abs(y - yc)
    plate = endf & (dyc < 0.26) & (z > 0.36) & (z < 0.48)
    lamp = endf & (dyc > 0.5 * width - 0.38) & (dyc < 0.5 * width - 0.06) & (z > body_top - 0.25) & (z < body_top - 0.08)
    car = _where((side & (z < 0.3)) | (endf & (z < 0.35)), (0.1, 0.1, 0.1), h.c1)
    car = _where(endf & front & (dyc < 0.45) & (z > 0.4) & (z < body_top - 0.15), (0.15, 0.15, 0.15), car)
    car = _where(lamp, _where(front, (0.95, 0.95, 0.85), (0.75, 0.05, 0.05)), car)
    car = _where(plate, (0.9, 0.9, 0.85), car)
    car = _where(side & (wr2 < 0.33**2), _where(wr2 < 0.19**2, (0.55, 0.55, 0.56), (0.04, 0.04, 0.04)), car)
    return car, plate, lamp, side, dyc


def _cabin_albedo(h: _Hit, roof, side, dyc):
    """Car cabins: glass between pillars, roof in the body colour. Returns ``(albedo, glass)``."""
    x, z, g = h.x, h.z, h.g
    zlo, zhi = g[2], g[5]
    pillar_x = (x - g[0] > 0.12) & (g[3] - x > 0.12) & (jnp.abs(x - 0.5 * (g[0] + g[3])) > 0.05)
    pillar_y = dyc < 0.5 * (g[4] - g[1]) - 0.1
    cab_glass = ~roof & (z > zlo + 0.05) & (z < zhi - 0.07) & jnp.where(side, pillar_x, pillar_y)
    sky_ref = 0.2 * jnp.clip((z - zlo) / jnp.maximum(zhi - zlo, 0.1), 0.0, 1.0)
    return _where(cab_glass, tuple(ci + sky_ref * k for ci, k in zip(h.c2, (0.8, 0.85, 0.9))), h.c1), cab_glass


def _street_furniture_albedo(h: _Hit, noise, leaf, leaf_detail):
    """Poles, signs, trunks, crowns, pedestrians: ``(pole, sign, sign_front, trunk, crown, ped)``."""
    c1, c2, prm, z = h.c1, h.c2, h.prm, h.z
    pole = _scale(c1, 0.9 + 0.1 * noise)
    ring = jnp.maximum(jnp.abs((h.y - prm[0]) / (0.5 * prm[2])), jnp.abs((z - prm[1]) / (0.5 * prm[3])))
    sign_front = h.nx < -0.5
    sign = _where(sign_front, _where((ring > 0.78) | (ring < 0.25), c2, c1), (0.55, 0.55, 0.56))
    trunk = _scale(c1, 0.75 + 0.5 * noise)
    crown = _scale(_lerp(c2, c1, noise), 0.7 + 0.3 * jnp.clip((z - h.g[2]) / h.g[5] + 0.5, 0.0, 1.0))
    crown = _where(leaf_detail > 0.5, _scale(crown, leaf), crown)
    f = z / jnp.maximum(prm[4], 0.5)
    ped = _where(f < 0.47, c2, c1)
    ped = _where(f >= 0.81, prm[:3], ped)
    ped = _where(f >= 0.92, _scale((1.0, 0.8, 0.6), prm[3]), ped)
    return pole, sign, sign_front, trunk, crown, ped


def surface_albedo(scene: S.Scene, prim_id, points, normals, footprint, *, geom_rows=None, materialize_gathers=True):
    """Albedo and LiDAR material flags at hit points.

    Colours travel as 3-tuples of ``(R,)`` arrays: XLA recomputes everything
    that feeds an ``(R, 3)`` array once per channel. Every category's
    material is evaluated at every point (one texture lookup each, shared),
    then the point's category picks its own.

    Args:
      scene: one scene.
      prim_id: ``(R,)`` int32 primitive ids (0 = no hit; those rows are junk).
      points: ``(x, y, z)`` world hit coordinates, each ``(R,)``, metres.
      normals: ``(nx, ny, nz)`` unit normals, each ``(R,)``.
      footprint: ``(R,)`` metres covered by one pixel at the hit (isotropic).
      geom_rows: ``gather_rows(scene.geom, prim_id)`` if already gathered.
      materialize_gathers: compute every gathered column into its own buffer
        first; a gather fused into the long texture fusion stops XLA's CPU
        backend from vectorising any of it (about 15x slower there).

    Returns:
      ``albedo`` 3-tuple of ``(R,)`` float32 in [0, 1], ``glass (R,)`` bool
      (dark, specular: weak LiDAR echo) and ``retro (R,)`` bool
      (retro-reflective: strong echo).
    """
    h = _hit(scene, prim_id, points, normals, footprint, geom_rows, materialize_gathers)
    f = _facade_coordinates(h)
    noise, cell = _texture_lookups(h, f)
    leaf = _foliage(h, noise)
    road_alb, road_retro = _road_albedo(scene, h, noise, cell)
    sw_alb = _sidewalk_albedo(h, noise, cell, leaf)
    bld, bld_glass = _building_albedo(h, f, noise, cell, leaf)
    car, plate, lamp, side, dyc = _car_body_albedo(h)
    cabin, cab_glass = _cabin_albedo(h, f.roof, side, dyc)
    pole, sign, sign_front, trunk, crown, ped = _street_furniture_albedo(h, noise, leaf, scene.leaf_detail)

    cat = h.cat
    albedo = ped
    for k, value in ((S.CROWN, crown), (S.TRUNK, trunk), (S.SIGN, sign), (S.POLE, pole), (S.CAR_CABIN, cabin),
                     (S.CAR_BODY, car), (S.BUILDING, bld), (S.SIDEWALK, sw_alb), (S.ROAD, road_alb)):
        albedo = _where(cat == k, value, albedo)
    glass = ((cat == S.BUILDING) & bld_glass) | ((cat == S.CAR_CABIN) & cab_glass)
    retro = ((cat == S.ROAD) & road_retro) | ((cat == S.CAR_BODY) & (plate | lamp)) | ((cat == S.SIGN) & sign_front)
    return tuple(jnp.clip(a, 0.0, 1.0) for a in albedo), glass, retro


def sky_color(scene: S.Scene, dirs):
    """Sky radiance for world directions ``(dx, dy, dz)``: gradient plus soft clouds (3-tuple)."""
    dx, dy, dz = dirs
    zen, hor = scene.sky[0], scene.sky[1]
    w = jnp.sqrt(jnp.clip(dz / 0.45, 0.0, 1.0))
    base = tuple(hor[i] + w * (zen[i] - hor[i]) for i in range(3))
    inv = 1.5 / (jnp.maximum(dz, 0.0) + 0.08)
    u, v = dx * inv, dy * inv
    seed = scene.texture_seed + jnp.uint32(17)
    cloud = 0.65 * value_noise2(seed, u, v) + 0.35 * value_noise2(seed, 3 * u, 3 * v)
    cover = 0.8 * jnp.clip((cloud - 0.55) / 0.25, 0.0, 1.0) * jnp.clip(dz * 8.0, 0.0, 1.0)
    return _lerp(base, (0.93, 0.93, 0.94), cover)


def shade(scene: S.Scene, albedo, normals, distance, lit):
    """Lambertian radiance with hemispherical ambient, cast shadows and distance haze.

    Args:
      scene: one scene.
      albedo: 3-tuple of ``(R,)`` albedos.
      normals: ``(nx, ny, nz)`` unit normals.
      distance: ``(R,)`` distance from the camera, metres.
      lit: ``(R,)`` bool, False where the sun is blocked.

    Returns:
      3-tuple of ``(R,)`` radiances (display space, about [0, 1.3]).
    """
    sun, ambient, exposure = scene.light[0], scene.light[1], scene.light[2]
    nx, ny, nz = normals
    lambert = jnp.maximum(nx * scene.sun_dir[0] + ny * scene.sun_dir[1] + nz * scene.sun_dir[2], 0.0)
    lambert = jnp.where(lit, lambert, 0.0)
    irradiance = ambient * (0.75 + 0.25 * nz) + sun * lambert
    haze = 1.0 - jnp.exp(-distance / 600.0)
    return tuple(exposure * (a * irradiance + haze * (scene.sky[1, i] - a * irradiance)) for i, a in enumerate(albedo))


_CATEGORY_GAIN = (0.0, 0.8, 0.8, 0.7, 0.6, 0.6, 0.6, 1.0, 0.8, 1.2, 0.7)


def lidar_intensity(prim_id, albedo, glass, retro, cos_incidence):
    """Reflectance in [0, 1] before noise: material gain, brightness, incidence.

    ``gain(category) * (0.15 + 0.7 * luminance) * (0.5 + 0.5 |cos|)``; 0.9 on
    retro-reflectors, 0.04 on glass. All inputs ``(R,)`` (albedo a 3-tuple).
    """
    cat = category_of(prim_id)
    gain = jnp.asarray(_CATEGORY_GAIN, jnp.float32)[cat]
    lum = 0.3 * albedo[0] + 0.59 * albedo[1] + 0.11 * albedo[2]
    value = gain * (0.15 + 0.7 * lum) * (0.5 + 0.5 * jnp.abs(cos_incidence))
    value = jnp.where(retro, 0.9, value)
    return jnp.where(glass, 0.04, value)
