"""Random street-corridor scenes as fixed-size primitive tables (pure jnp).

World frame: x along the street, y to the left, z up, metres; the road is the
plane ``z = 0`` and its centre line is ``y = 0``. The ego vehicle drives in the
right-hand lane near ``x = 0``.

Every scene has the same number of primitives of each type, in a fixed order
(an ``active`` flag switches slots off), so :func:`sample_scene` is jittable
and vmappable over keys. The table index of a primitive plus one is its
*primitive id*; id 0 means "no hit" (sky). Rows:

====================  =======================================================
index                 primitive
====================  =======================================================
0                     road plane ``z = 0`` (ROAD)
1 .. 45               axis-aligned boxes: 2 sidewalks (raised, curb = side
                      face), 20 buildings, 10 car bodies, 10 car cabins,
                      3 sign panels
46 .. 65              vertical cylinders: 6 poles, 6 trunks, 8 pedestrians
66 .. 71              axis-aligned ellipsoids: 6 tree crowns
====================  =======================================================

``geom`` per row: box ``(xmin, ymin, zmin, xmax, ymax, zmax)``; cylinder
``(cx, cy, radius, z0, z1, 0)``; ellipsoid ``(cx, cy, cz, rx, ry, rz)``.
Colours are albedos in [0, 1] (display space); ``params`` hold per-category
texture parameters (see :mod:`lccnet_jax.data.synthetic.shading`).

Layout per seed: road half-width 5.5-8 m; sidewalks 2-4.5 m wide, 10-18 cm
curbs; per side 10 buildings (8-24 m long, 6-24 m high, random gaps and
setbacks, plaster / block / panel walls, window grids, shop fronts); 8 parked
cars along the curbs and 2 in traffic (random size, colour, van shape);
poles (some carrying signs), trees and pedestrians on the sidewalks, a few
pedestrians crossing ahead; sun elevation 20-65 deg at any azimuth, a quarter
of the scenes overcast. The ego LiDAR sits ``lidar_height_m`` above the road
in the right-hand lane, with yaw +-3 deg and pitch/roll +-1 deg by default.

:class:`SceneVariation` widens what stays fixed by default, so that the depth
image of a decalibrated cloud cannot tell the decalibration without the
camera image: the LiDAR height over the road, its attitude and heading in
the street, and the camera's mount on the LiDAR (``T_cam_lidar`` per scene,
a perturbation of KITTI's); and it turns facades into vegetation (hedges,
tree lines; every facade in an open-road scene, whose sidewalks are grass
verges). With its defaults, scenes are those of the fixed KITTI rig in a
built-up street.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from lccnet_jax.data.synthetic.barrier import materialize

# Categories (per-pixel / per-point semantic class).
SKY, ROAD, SIDEWALK, BUILDING, CAR_BODY, CAR_CABIN, POLE, SIGN, TRUNK, CROWN, PEDESTRIAN = range(11)
CATEGORY_NAMES = (
    "sky", "road", "sidewalk", "building", "car_body", "car_cabin",
    "pole", "sign", "trunk", "crown", "pedestrian",
)

N_BUILDINGS_PER_SIDE = 10
N_CARS = 10
N_SIGNS = 3
N_POLES = 6
N_TREES = 6
N_PEDESTRIANS = 8

N_BOXES = 2 + 2 * N_BUILDINGS_PER_SIDE + 2 * N_CARS + N_SIGNS
N_CYLINDERS = N_POLES + N_TREES + N_PEDESTRIANS
N_ELLIPSOIDS = N_TREES
BOX_START = 1
CYL_START = BOX_START + N_BOXES
ELL_START = CYL_START + N_CYLINDERS
N_PRIMITIVES = ELL_START + N_ELLIPSOIDS

_SIDEWALK0 = BOX_START
_BUILDING0 = _SIDEWALK0 + 2
_CARBODY0 = _BUILDING0 + 2 * N_BUILDINGS_PER_SIDE
_CABIN0 = _CARBODY0 + N_CARS

_CATEGORY_OF_ID = np.concatenate([
    [SKY, ROAD], [SIDEWALK] * 2, [BUILDING] * (2 * N_BUILDINGS_PER_SIDE), [CAR_BODY] * N_CARS,
    [CAR_CABIN] * N_CARS, [SIGN] * N_SIGNS, [POLE] * N_POLES, [TRUNK] * N_TREES,
    [PEDESTRIAN] * N_PEDESTRIANS, [CROWN] * N_TREES,
]).astype(np.int32)

_FACADE_COLOURS = np.array(
    [[0.80, 0.72, 0.58], [0.88, 0.84, 0.74], [0.62, 0.62, 0.62], [0.58, 0.30, 0.22],
     [0.78, 0.60, 0.35], [0.90, 0.90, 0.88], [0.60, 0.66, 0.72], [0.42, 0.32, 0.26]],
    dtype=np.float32,
)
_CAR_COLOURS = np.array(
    [[0.92, 0.92, 0.92], [0.07, 0.07, 0.08], [0.70, 0.72, 0.74], [0.40, 0.42, 0.45],
     [0.65, 0.08, 0.07], [0.10, 0.20, 0.50], [0.10, 0.30, 0.20], [0.75, 0.68, 0.55],
     [0.85, 0.70, 0.10]],
    dtype=np.float32,
)
_CLOTH_COLOURS = np.array(
    [[0.10, 0.10, 0.12], [0.15, 0.20, 0.40], [0.60, 0.10, 0.10], [0.85, 0.85, 0.82],
     [0.40, 0.40, 0.42], [0.55, 0.45, 0.30], [0.15, 0.35, 0.20], [0.80, 0.60, 0.15]],
    dtype=np.float32,
)
# Sign (background, border) pairs: warning, blue info, yellow priority, white.
_SIGN_COLOURS = np.array(
    [[[0.92, 0.92, 0.90], [0.75, 0.08, 0.08]], [[0.10, 0.25, 0.65], [0.92, 0.92, 0.90]],
     [[0.90, 0.75, 0.10], [0.92, 0.92, 0.90]], [[0.92, 0.92, 0.90], [0.08, 0.08, 0.08]]],
    dtype=np.float32,
)


class SceneVariation(NamedTuple):
    """Half-ranges of the uniform per-scene draws of the sensor poses, and the vegetation shares (static).

    Attributes:
      lidar_height_m: the LiDAR origin's height over the road is
        ``lidar_height_m +- this``, metres.
      tilt_deg: ego pitch and roll, each ``+- this``, degrees.
      yaw_deg: ego heading relative to the street, ``+- this``, degrees.
      rig_translation_m: the camera's offset from its KITTI mount, each
        camera axis ``+- this``, metres.
      rig_rotation_deg: the camera's rotation from its KITTI mount, about
        each camera axis ``+- this``, degrees.
      vegetation: probability that a facade is vegetation instead (a hedge
        1.2-3.5 m high, or a tree line 6-16 m high).
      open_road: probability that a scene is an open road: every facade is
        vegetation and the sidewalks are grass verges.
    """

    lidar_height_m: float = 0.0
    tilt_deg: float = 1.0
    yaw_deg: float = 3.0
    rig_translation_m: float = 0.0
    rig_rotation_deg: float = 0.0
    vegetation: float = 0.0
    open_road: float = 0.0


class Scene(NamedTuple):
    """One street scene; every field has a fixed shape (leading batch axes allowed).

    Attributes:
      geom: ``(P, 6)`` float32 primitive geometry (see module docstring), metres.
      category: ``(P,)`` int32 category of each row.
      active: ``(P,)`` bool; inactive rows are never hit.
      color: ``(P, 3)`` float32 main albedo.
      color2: ``(P, 3)`` float32 secondary albedo (trim, border, trousers, ...).
      params: ``(P, 6)`` float32 texture parameters.
      road: ``(8,)`` float32 ``(half_width, sidewalk_left, sidewalk_right,
        curb_height, centre_line_style, marking_phase, crosswalk_x, crosswalk_on)``.
      asphalt: ``(3,)`` float32 road albedo.
      sun_dir: ``(3,)`` float32 unit vector towards the sun (world frame).
      light: ``(3,)`` float32 ``(sun_intensity, ambient, exposure)``.
      sky: ``(2, 3)`` float32 zenith and horizon colours.
      T_world_lidar: ``(4, 4)`` float32 LiDAR pose in the world.
      texture_seed: ``()`` uint32 seed of the procedural textures.
      rig_delta: ``(4, 4)`` float32 camera mount relative to KITTI's:
        ``T_cam_lidar = rig_delta @ T_cam2_velo`` (identity with no rig spread).
      leaf_detail: ``()`` float32, 1 where tree crowns carry the leaf texture
        of the vegetation facades (scenes drawn with vegetation), else 0.
    """

    geom: jax.Array
    category: jax.Array
    active: jax.Array
    color: jax.Array
    color2: jax.Array
    params: jax.Array
    road: jax.Array
    asphalt: jax.Array
    sun_dir: jax.Array
    light: jax.Array
    sky: jax.Array
    T_world_lidar: jax.Array
    texture_seed: jax.Array
    rig_delta: jax.Array
    leaf_detail: jax.Array


class _Draws:
    """Hands out pieces of one uniform draw.

    One RNG call per scene instead of ~100 keeps compilation fast (each
    threefry call is compiled separately); draws are consumed in a fixed
    order, so a seed always gives the same scene.
    """

    def __init__(self, key, size: int = 2048):
        self._u = jax.random.uniform(key, (size,))
        self._next = 0

    def uniform(self, lo, hi, shape=()):
        n = int(np.prod(shape, dtype=np.int64))
        if self._next + n > self._u.shape[0]:
            raise RuntimeError("scene sampler ran out of random draws; raise _Draws size")
        u = self._u[self._next:self._next + n].reshape(shape)
        self._next += n
        return lo + (hi - lo) * u

    def bernoulli(self, p, shape=()):
        return self.uniform(0.0, 1.0, shape) < p

    def randint(self, n: int, shape=()):
        return jnp.minimum(jnp.floor(self.uniform(0.0, n, shape)), n - 1).astype(jnp.int32)

    def sign(self, shape=()):
        return jnp.where(self.bernoulli(0.5, shape), 1.0, -1.0)


def _rot(axis: int, angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = jnp.eye(3)
    R = R.at[i, i].set(c).at[j, j].set(c)
    return R.at[i, j].set(-s).at[j, i].set(s)


def _pick(r: _Draws, palette: np.ndarray, n: int, jitter: float):
    """``n`` palette rows with multiplicative jitter, ``(n,) + palette.shape[1:]``."""
    base = jnp.asarray(palette)[r.randint(palette.shape[0], (n,))]
    return jnp.clip(base * r.uniform(1.0 - jitter, 1.0 + jitter, base.shape), 0.0, 1.0)


def _box(xmin, ymin, zmin, xmax, ymax, zmax):
    return jnp.stack(jnp.broadcast_arrays(xmin, ymin, zmin, xmax, ymax, zmax), axis=-1)


def _buildings(r: _Draws, half_width, sidewalk):
    """20 facade boxes, 10 per side, laid end to end with random gaps."""
    n = N_BUILDINGS_PER_SIDE
    length = r.uniform(8.0, 24.0, (2, n))
    gap = jnp.where(r.bernoulli(0.35, (2, n)), r.uniform(2.0, 9.0, (2, n)), 0.0)
    x0 = r.uniform(-75.0, -55.0, (2, 1))
    xmin = x0 + jnp.cumsum(length + gap, axis=1) - length
    setback = r.uniform(0.0, 1.5, (2, n))
    depth = r.uniform(8.0, 16.0, (2, n))
    height = r.uniform(6.0, 24.0, (2, n))
    front = (half_width + sidewalk)[:, None] + setback  # distance of the facade from y = 0
    side = jnp.array([1.0, -1.0])[:, None]
    y_near, y_far = side * front, side * (front + depth)
    geom = _box(xmin, jnp.minimum(y_near, y_far), -1.0, xmin + length, jnp.maximum(y_near, y_far), height)
    active = r.bernoulli(0.93, (2, n))
    color = _pick(r, _FACADE_COLOURS, 2 * n, 0.08)
    trim = jnp.where(r.bernoulli(0.6, (2 * n, 1)), jnp.array([0.9, 0.9, 0.88]), jnp.array([0.25, 0.24, 0.23]))
    params = jnp.stack(
        [
            r.uniform(2.8, 3.6, (2, n)),  # floor height
            r.uniform(2.0, 3.6, (2, n)),  # window spacing
            r.uniform(0.35, 0.65, (2, n)),  # window width / spacing
            r.uniform(1.1, 1.8, (2, n)),  # window height
            r.randint(2, (2, n)).astype(jnp.float32),  # shop front on floor 0
            r.randint(3, (2, n)).astype(jnp.float32),  # wall style
        ],
        axis=-1,
    )
    flat = lambda a: a.reshape((2 * n,) + a.shape[2:])
    return flat(geom), flat(active), color, trim, flat(params)


def _cars(r: _Draws, half_width, ego_y):
    """10 cars (body box + cabin box): 4 parked per side, 2 in traffic."""
    n_side = 4
    length = r.uniform(3.8, 4.9, (N_CARS,))
    width = r.uniform(1.65, 1.9, (N_CARS,))
    gap = r.uniform(0.8, 14.0, (2, n_side))
    start = r.uniform(-25.0, 8.0, (2, 1))
    l_park = length[: 2 * n_side].reshape(2, n_side)
    x_park = start + jnp.cumsum(l_park + gap, axis=1) - l_park / 2 - gap
    w_park = width[: 2 * n_side].reshape(2, n_side)
    y_park = jnp.array([1.0, -1.0])[:, None] * (half_width - 0.3 - w_park / 2 - r.uniform(0.0, 0.25, (2, n_side)))
    x_traffic = jnp.stack([r.uniform(12.0, 45.0), r.uniform(8.0, 60.0)])
    y_traffic = jnp.stack([ego_y + r.uniform(-0.3, 0.3), r.uniform(1.2, 1.9)])
    xc = jnp.concatenate([x_park.reshape(-1), x_traffic])
    yc = jnp.concatenate([y_park.reshape(-1), y_traffic])
    active = jnp.concatenate([r.bernoulli(0.8, (2 * n_side,)), r.bernoulli(0.45, (2,))])
    body_top = r.uniform(0.85, 1.05, (N_CARS,))
    van = r.bernoulli(0.2, (N_CARS,))
    top = jnp.where(van, r.uniform(1.7, 2.0, (N_CARS,)), r.uniform(1.4, 1.58, (N_CARS,)))
    cabin_len = length * jnp.where(van, 0.72, r.uniform(0.45, 0.6, (N_CARS,)))
    heading = r.sign((N_CARS,)).at[8].set(1.0).at[9].set(-1.0)
    cabin_x = xc - heading * (length - cabin_len) * jnp.where(van, 0.5, 0.25)
    body = _box(xc - length / 2, yc - width / 2, 0.12, xc + length / 2, yc + width / 2, body_top)
    cw = width / 2 - 0.07
    cabin = _box(cabin_x - cabin_len / 2, yc - cw, body_top, cabin_x + cabin_len / 2, yc + cw, top)
    color = _pick(r, _CAR_COLOURS, N_CARS, 0.06)
    glass = jnp.broadcast_to(jnp.array([0.06, 0.07, 0.09]), (N_CARS, 3))
    params = jnp.stack([heading, xc, yc, length, width, body_top], axis=-1)
    return body, cabin, active, color, glass, params


def _sidewalks(r: _Draws, half_width, sidewalk, curb):
    """Sidewalks: raised slabs from the curb to well behind the facades; ``(geom, color, params)``."""
    geom = jnp.stack([
        _box(-200.0, half_width, -1.0, 400.0, half_width + sidewalk[0] + 40.0, curb),
        _box(-200.0, -(half_width + sidewalk[1] + 40.0), -1.0, 400.0, -half_width, curb),
    ])
    color = jnp.broadcast_to(r.uniform(0.5, 0.62) * jnp.array([1.0, 0.99, 0.96]), (2, 3))
    params = jnp.stack([jnp.stack([half_width, s + half_width, curb, 0.0, 0.0, 0.0]) for s in sidewalk])
    return geom, color, params


class _Poles(NamedTuple):
    x: jax.Array
    y: jax.Array
    radius: jax.Array
    height: jax.Array
    active: jax.Array
    color: jax.Array


class _Signs(NamedTuple):
    geom: jax.Array
    active: jax.Array
    colors: jax.Array  # (N_SIGNS, 2, 3): face, border
    params: jax.Array


def _poles_and_signs(r: _Draws, half_width) -> tuple[_Poles, _Signs]:
    """Poles along the curb; the first ``N_SIGNS`` may carry a sign panel facing -x."""
    p_x = r.uniform(-30.0, 100.0, (N_POLES,))
    p_y = r.sign((N_POLES,)) * (half_width + r.uniform(0.35, 0.7, (N_POLES,)))
    p_r = r.uniform(0.05, 0.14, (N_POLES,))
    p_h = r.uniform(3.5, 8.5, (N_POLES,))
    p_active = r.bernoulli(0.85, (N_POLES,))
    p_color = _pick(r, np.array([[0.55, 0.56, 0.57], [0.18, 0.25, 0.2], [0.12, 0.12, 0.13]], np.float32), N_POLES, 0.1)
    s_w = r.uniform(0.5, 0.9, (N_SIGNS,))
    s_h = r.uniform(0.5, 0.9, (N_SIGNS,))
    s_zc = jnp.maximum(p_h[:N_SIGNS] - r.uniform(0.3, 1.2, (N_SIGNS,)), 2.3)
    s_x = p_x[:N_SIGNS] - p_r[:N_SIGNS]
    s_y = p_y[:N_SIGNS]
    s_geom = _box(s_x - 0.05, s_y - s_w / 2, s_zc - s_h / 2, s_x - 0.01, s_y + s_w / 2, s_zc + s_h / 2)
    s_active = p_active[:N_SIGNS] & r.bernoulli(0.75, (N_SIGNS,))
    s_cols = _pick(r, _SIGN_COLOURS.reshape(-1, 6), N_SIGNS, 0.03).reshape(N_SIGNS, 2, 3)
    s_params = jnp.stack([s_y, s_zc, s_w, s_h, jnp.zeros(N_SIGNS), jnp.zeros(N_SIGNS)], axis=-1)
    return _Poles(p_x, p_y, p_r, p_h, p_active, p_color), _Signs(s_geom, s_active, s_cols, s_params)


class _Trees(NamedTuple):
    x: jax.Array
    y: jax.Array
    radius: jax.Array
    trunk_height: jax.Array
    crown_radius: jax.Array
    crown_half_height: jax.Array
    active: jax.Array
    crown_color: jax.Array
    trunk_color: jax.Array


def _trees(r: _Draws, half_width, sidewalk) -> _Trees:
    """Trees on the sidewalks: trunk cylinder + crown ellipsoid."""
    t_left = r.bernoulli(0.5, (N_TREES,))
    t_x = r.uniform(-30.0, 100.0, (N_TREES,))
    t_sw = jnp.where(t_left, sidewalk[0], sidewalk[1])
    t_y = jnp.where(t_left, 1.0, -1.0) * (half_width + t_sw * r.uniform(0.35, 0.7, (N_TREES,)))
    t_r = r.uniform(0.1, 0.22, (N_TREES,))
    t_h = r.uniform(2.0, 3.5, (N_TREES,))
    cr_h = r.uniform(1.3, 2.8, (N_TREES,))
    cr_v = r.uniform(1.4, 2.8, (N_TREES,))
    t_active = r.bernoulli(0.7, (N_TREES,))
    crown_col = _pick(r, np.array([[0.25, 0.40, 0.15], [0.18, 0.32, 0.12], [0.35, 0.45, 0.18]], np.float32), N_TREES, 0.1)
    trunk_col = jnp.array([0.36, 0.26, 0.18]) * r.uniform(0.8, 1.15, (N_TREES, 1))
    return _Trees(t_x, t_y, t_r, t_h, cr_h, cr_v, t_active, crown_col, trunk_col)


class _Pedestrians(NamedTuple):
    x: jax.Array
    y: jax.Array
    radius: jax.Array
    height: jax.Array
    active: jax.Array
    shirt: jax.Array
    trousers: jax.Array
    skin: jax.Array
    hair: jax.Array


def _pedestrians(r: _Draws, half_width, sidewalk) -> _Pedestrians:
    """Pedestrians: mostly on the sidewalks, some crossing the road ahead."""
    q_left = r.bernoulli(0.5, (N_PEDESTRIANS,))
    q_road = r.bernoulli(0.15, (N_PEDESTRIANS,))
    q_sw = jnp.where(q_left, sidewalk[0], sidewalk[1])
    q_y_sw = jnp.where(q_left, 1.0, -1.0) * (half_width + q_sw * r.uniform(0.15, 0.85, (N_PEDESTRIANS,)))
    q_y_road = r.uniform(-1.0, 1.0, (N_PEDESTRIANS,)) * (half_width - 0.6)
    q_y = jnp.where(q_road, q_y_road, q_y_sw)
    q_x = jnp.where(q_road, r.uniform(9.0, 40.0, (N_PEDESTRIANS,)), r.uniform(-20.0, 60.0, (N_PEDESTRIANS,)))
    q_r = r.uniform(0.17, 0.26, (N_PEDESTRIANS,))
    q_h = r.uniform(1.5, 1.92, (N_PEDESTRIANS,))
    q_active = r.bernoulli(0.6, (N_PEDESTRIANS,))
    shirt = _pick(r, _CLOTH_COLOURS, N_PEDESTRIANS, 0.1)
    trousers = _pick(r, _CLOTH_COLOURS[[0, 1, 4, 5]], N_PEDESTRIANS, 0.1)
    skin = jnp.array([0.85, 0.65, 0.5]) * r.uniform(0.45, 1.0, (N_PEDESTRIANS, 1))
    hair = r.uniform(0.05, 0.35, (N_PEDESTRIANS, 1))
    return _Pedestrians(q_x, q_y, q_r, q_h, q_active, shirt, trousers, skin, hair)


def _primitive_tables(sidewalks, buildings, cars, poles: _Poles, signs: _Signs, trees: _Trees, peds: _Pedestrians):
    """The ``(P, ...)`` tables ``geom, active, color, color2, params``, rows in the module docstring's order."""
    sw_geom, sw_color, sw_params = sidewalks
    b_geom, b_active, b_color, b_trim, b_params = buildings
    c_body, c_cabin, c_active, c_color, c_glass, c_params = cars
    zeros = lambda n: jnp.zeros((n,))
    cyl_geom = jnp.concatenate([
        jnp.stack([poles.x, poles.y, poles.radius, zeros(N_POLES), poles.height, zeros(N_POLES)], -1),
        jnp.stack([trees.x, trees.y, trees.radius, zeros(N_TREES), trees.trunk_height + 0.5 * trees.crown_half_height,
                   zeros(N_TREES)], -1),
        jnp.stack([peds.x, peds.y, peds.radius, zeros(N_PEDESTRIANS), peds.height, zeros(N_PEDESTRIANS)], -1),
    ])
    ell_geom = jnp.stack([trees.x, trees.y, trees.trunk_height + 0.75 * trees.crown_half_height, trees.crown_radius,
                          trees.crown_radius, trees.crown_half_height], -1)

    geom = jnp.concatenate([jnp.zeros((1, 6)), sw_geom, b_geom, c_body, c_cabin, signs.geom, cyl_geom, ell_geom])
    active = jnp.concatenate([
        jnp.ones((3,), bool), b_active, c_active, c_active, signs.active, poles.active, trees.active, peds.active,
        trees.active,
    ])
    color = jnp.concatenate([
        jnp.zeros((1, 3)), sw_color, b_color, c_color, c_color, signs.colors[:, 0], poles.color, trees.trunk_color,
        peds.shirt, trees.crown_color,
    ])
    color2 = jnp.concatenate([
        jnp.zeros((1, 3)), sw_color * 1.15, b_trim, c_glass, c_glass, signs.colors[:, 1], poles.color * 0.8,
        trees.trunk_color * 0.6, peds.trousers, trees.crown_color * 0.55,
    ])
    ped_params = jnp.concatenate([peds.skin, peds.hair, peds.height[:, None], zeros(N_PEDESTRIANS)[:, None]], -1)
    params = jnp.concatenate([
        jnp.zeros((1, 6)), sw_params, b_params, c_params, c_params, signs.params,
        jnp.zeros((N_POLES + N_TREES, 6)), ped_params, jnp.zeros((N_TREES, 6)),
    ])
    return geom, active, color, color2, params


def _lighting(r: _Draws):
    """Sun direction, ``(sun_intensity, ambient, exposure)`` and the sky colours; a quarter of scenes are overcast."""
    overcast = r.bernoulli(0.25)
    sun_el = jnp.deg2rad(r.uniform(20.0, 65.0))
    sun_az = r.uniform(-np.pi, np.pi)
    sun_dir = jnp.stack([jnp.cos(sun_el) * jnp.cos(sun_az), jnp.cos(sun_el) * jnp.sin(sun_az), jnp.sin(sun_el)])
    sun_intensity = jnp.where(overcast, 0.25, r.uniform(0.7, 0.9))
    ambient = jnp.where(overcast, 0.8, r.uniform(0.35, 0.5))
    light = jnp.stack([sun_intensity, ambient, r.uniform(0.92, 1.1)])
    clear_sky = jnp.array([[0.35, 0.55, 0.85], [0.80, 0.86, 0.93]])
    grey_sky = jnp.array([[0.70, 0.72, 0.75], [0.88, 0.89, 0.90]])
    sky = jnp.where(overcast, grey_sky, clear_sky) * r.uniform(0.95, 1.05, (2, 1))
    return sun_dir, light, sky


def _road(r: _Draws, half_width, sidewalk, curb):
    """The road row of :class:`Scene` (markings, crosswalk) and the asphalt albedo."""
    line_style = jnp.searchsorted(jnp.array([0.6, 0.85]), r.uniform(0.0, 1.0), side="right")
    road = jnp.stack([
        half_width, sidewalk[0], sidewalk[1], curb, line_style.astype(jnp.float32),
        r.uniform(0.0, 9.0), r.uniform(12.0, 45.0), r.bernoulli(0.3).astype(jnp.float32),
    ])
    asphalt = r.uniform(0.22, 0.36) * jnp.array([1.0, 1.0, 1.03])
    return road, asphalt


def _lidar_pose(r: _Draws, ego_y, spread: SceneVariation):
    """``T_world_lidar`` at height 0: the ego lane position with a yaw, pitch and roll."""
    yaw = jnp.deg2rad(r.uniform(-spread.yaw_deg, spread.yaw_deg))
    pitch = jnp.deg2rad(r.uniform(-spread.tilt_deg, spread.tilt_deg))
    roll = jnp.deg2rad(r.uniform(-spread.tilt_deg, spread.tilt_deg))
    R = _rot(2, yaw) @ _rot(1, pitch) @ _rot(0, roll)
    return jnp.eye(4).at[:3, :3].set(R).at[:3, 3].set(jnp.stack([0.0, ego_y, 0.0]))


def _rig_delta(r: _Draws, spread: SceneVariation):
    """``(4, 4)`` camera-frame perturbation of the camera mount (``Rz Ry Rx``, then the offset)."""
    angles = jnp.deg2rad(r.uniform(-spread.rig_rotation_deg, spread.rig_rotation_deg, (3,)))
    offset = r.uniform(-spread.rig_translation_m, spread.rig_translation_m, (3,))
    R = _rot(2, angles[2]) @ _rot(1, angles[1]) @ _rot(0, angles[0])
    return jnp.eye(4).at[:3, :3].set(R).at[:3, 3].set(offset)


_FOLIAGE_COLOURS = np.array(
    [[0.22, 0.34, 0.12], [0.16, 0.28, 0.10], [0.30, 0.38, 0.14], [0.26, 0.30, 0.12], [0.20, 0.30, 0.16]],
    dtype=np.float32,
)
FOLIAGE_STYLE = 3.0  # building wall style (params column 5) of a vegetation facade


def _vegetation(r: _Draws, variation: SceneVariation, geom, color, color2, params):
    """Turns a random share of the facades (all of them in an open-road scene) into vegetation.

    Returns the updated ``geom, color, color2, params`` tables: a vegetation
    facade keeps its footprint, gets a hedge or tree-line height, a foliage
    colour and wall style :data:`FOLIAGE_STYLE`; in an open-road scene the
    sidewalk rows' ``params[3]`` is 1 (grass verges).
    """
    n = 2 * N_BUILDINGS_PER_SIDE
    open_road = r.bernoulli(variation.open_road)
    veg = r.bernoulli(variation.vegetation, (n,)) | open_road
    height = jnp.where(r.bernoulli(0.6, (n,)), r.uniform(1.2, 3.5, (n,)), r.uniform(6.0, 16.0, (n,)))
    leaf = _pick(r, _FOLIAGE_COLOURS, n, 0.12)
    rows = slice(_BUILDING0, _BUILDING0 + n)
    geom = geom.at[rows, 5].set(jnp.where(veg, height, geom[rows, 5]))
    color = color.at[rows].set(jnp.where(veg[:, None], leaf, color[rows]))
    color2 = color2.at[rows].set(jnp.where(veg[:, None], 0.5 * leaf, color2[rows]))
    params = params.at[rows, 5].set(jnp.where(veg, FOLIAGE_STYLE, params[rows, 5]))
    sw = slice(_SIDEWALK0, _SIDEWALK0 + 2)
    params = params.at[sw, 3].set(open_road.astype(jnp.float32))
    return geom, color, color2, params


def sample_scene(key: jax.Array, *, lidar_height_m: float = 1.73, variation: SceneVariation = SceneVariation()) -> Scene:
    """Draws one random street scene.

    The parts are drawn in a fixed order from one stream of uniforms
    (:class:`_Draws`), so a key always gives the same scene: the street,
    sidewalks, buildings, cars, poles and signs, trees, pedestrians, the
    light, the road markings, the LiDAR pose, the texture seed, then the
    height, rig and vegetation draws of ``variation`` (last, so that the
    default variation leaves every earlier draw, hence the scene, as it was).

    Args:
      key: a JAX PRNG key.
      lidar_height_m: LiDAR origin above the road before the ego tilt, metres.
      variation: the per-scene draws (:class:`SceneVariation`).

    Returns:
      The :class:`Scene` (fixed shapes: ``P = N_PRIMITIVES`` rows).
    """
    r = _Draws(key)
    half_width = r.uniform(5.5, 8.0)
    sidewalk = r.uniform(2.0, 4.5, (2,))
    curb = r.uniform(0.10, 0.18)
    ego_y = -r.uniform(1.3, 2.0)
    sidewalks = _sidewalks(r, half_width, sidewalk, curb)
    buildings = _buildings(r, half_width, sidewalk)
    cars = _cars(r, half_width, ego_y)
    poles, signs = _poles_and_signs(r, half_width)
    trees = _trees(r, half_width, sidewalk)
    peds = _pedestrians(r, half_width, sidewalk)
    geom, active, color, color2, params = _primitive_tables(sidewalks, buildings, cars, poles, signs, trees, peds)
    sun_dir, light, sky = _lighting(r)
    road, asphalt = _road(r, half_width, sidewalk, curb)
    T_world_lidar = _lidar_pose(r, ego_y, variation)
    texture_seed = jnp.floor(r.uniform(0.0, 2.0**24)).astype(jnp.uint32)
    height = lidar_height_m + r.uniform(-variation.lidar_height_m, variation.lidar_height_m)
    T_world_lidar = T_world_lidar.at[2, 3].set(height)
    rig_delta = _rig_delta(r, variation)
    geom, color, color2, params = _vegetation(r, variation, geom, color, color2, params)

    # Materialise the tables: the casts read each entry as a scalar, and an
    # unmaterialised concatenation would be re-evaluated per ray and entry.
    table = lambda a: materialize(jnp.asarray(a, jnp.float32))
    return Scene(
        geom=table(geom), category=jnp.asarray(_CATEGORY_OF_ID[1:]), active=materialize(active),
        color=table(jnp.clip(color, 0.0, 1.0)), color2=table(jnp.clip(color2, 0.0, 1.0)),
        params=table(params), road=table(road), asphalt=table(asphalt),
        sun_dir=table(sun_dir), light=table(light), sky=table(sky),
        T_world_lidar=table(T_world_lidar), texture_seed=texture_seed, rig_delta=table(rig_delta),
        leaf_detail=jnp.float32(variation.vegetation > 0 or variation.open_road > 0),
    )


def category_of_id() -> np.ndarray:
    """``(N_PRIMITIVES + 1,)`` int32 category of each primitive id (id 0 = sky)."""
    return _CATEGORY_OF_ID.copy()
