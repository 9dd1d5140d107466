"""Scene descriptions (analytic primitives in the rig frame) and the five dataset presets.

The rig frame is the panorama's: x right, y down, z forward, origin at the rig centre, metres. A scene is a tuple of
primitives, each with its own :class:`~romnistereo.synth.textures.Material`, plus lighting and a sky. Geometry never
comes closer than the preset's minimum depth to the rig centre (so the ground-truth inverse depth stays within
``[0, 1/min_depth]``, the sweep's range) and never encloses a camera: solids keep the rig centre outside, and the
only primitives around the rig (room walls, the background sphere) face it from at least ``min_depth`` away.

Presets (minimum depth written as ``config.omnimvs_sweep_min_depth``):

* ``omnithings`` (1.0 m): random textured spheres, ellipsoids, oriented boxes and cylinders, one per cell of a
  jittered ~46 deg grid of directions over latitudes +-52 deg (14 cells, 85 % of them filled) plus about one
  above or below, their nearest points uniform in inverse depth from 1.0 m to ~0.55 R, inside a textured background
  sphere of radius R in 16-32 m, so every pixel has a finite depth (as in OmniThings). Each object stays within its
  cell as seen from the rig centre, so objects fill most of the panorama but seldom hide one another.
* ``omnihouse`` (1.0 m): a room (floor, ceiling, four walls as planes) 4-10 m wide with cabinets, tables on legs,
  beds/sofas, pillars, pictures and doors on the walls, lamps.
* ``sunny``, ``cloudy``, ``sunset`` (1.65 m, the urban rig's own value): one street family (road plane 1.8-2.3 m
  below the rig, sidewalks, building blocks along both sides, cars, poles, trees), rotated to a random heading, with
  the sky at infinity (inverse depth 0). The three presets draw the geometry and materials from the same random
  stream, so one seed gives one street under three lightings.

1.0 m for the indoor/object presets keeps 0.4 m between any surface and the nearest camera (the cameras sit 0.6 m
from the centre) while still covering close range, where OmniThings/OmniHouse have much of their content.

Each frame is seeded from ``(seed, family, frame)`` (geometry, materials) and ``(seed, preset, frame)`` (lighting),
so frame k never depends on how many frames are rendered or in what order.
"""

from __future__ import annotations

import colorsys
import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from romnistereo.synth.textures import Lighting, Material, Sky

Vec3 = tuple[float, float, float]
#: A 3x3 rotation, row-major, mapping the primitive's local axes to the rig frame (columns = local axes).
Mat3 = tuple[float, float, float, float, float, float, float, float, float]

_IDENTITY: Mat3 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
#: Angular pixel size (rad) of the urban rig at the default scale 0.25, the resolution textures are designed for:
#: at the distance a material is made for, its base period spans BASE_PERIOD_PX pixels there.
DESIGN_PIXEL_ANGLE = 0.0204
BASE_PERIOD_PX = 32.0
#: Surfaces keep this factor above the minimum depth, so that float32 GT never rounds above 1/min_depth.
DEPTH_MARGIN = 1.02
#: Street furniture (poles, trees) is placed within this distance (m) along the street.
POLE_REACH = 60.0


def _mat(m: np.ndarray) -> Mat3:
    return tuple(float(v) for v in np.asarray(m, dtype=np.float64).reshape(9))  # type: ignore[return-value]


def _vec(v: np.ndarray | list[float] | tuple[float, ...]) -> Vec3:
    return tuple(float(x) for x in np.asarray(v, dtype=np.float64).reshape(3))  # type: ignore[return-value]


def _local(center: Vec3, rotation: Mat3) -> np.ndarray:
    """The rig centre in the primitive's local frame: ``R^T (0 - c)``."""
    return -(np.asarray(rotation).reshape(3, 3).T @ np.asarray(center))


@dataclass(frozen=True)
class Sphere:
    """Solid sphere seen from outside."""

    center: Vec3
    radius: float
    material: Material

    def distance(self) -> float:
        """Distance (m) from the rig centre to the surface; negative if the centre is inside."""
        return float(np.linalg.norm(self.center)) - self.radius

    def bounds(self) -> tuple[Vec3, float] | None:
        return self.center, self.radius


@dataclass(frozen=True)
class Ellipsoid:
    """Solid ellipsoid with semi-axes ``radii`` along the local axes (the columns of ``rotation``)."""

    center: Vec3
    rotation: Mat3
    radii: Vec3
    material: Material

    def distance(self) -> float:
        """A lower bound (m) on the distance from the rig centre (via the enclosing sphere)."""
        return float(np.linalg.norm(self.center)) - max(self.radii)

    def bounds(self) -> tuple[Vec3, float] | None:
        return self.center, max(self.radii)


@dataclass(frozen=True)
class Box:
    """Solid oriented box with ``half_extents`` along the local axes."""

    center: Vec3
    rotation: Mat3
    half_extents: Vec3
    material: Material

    def distance(self) -> float:
        """Exact signed distance (m) from the rig centre (negative inside)."""
        q = np.abs(_local(self.center, self.rotation)) - np.asarray(self.half_extents)
        return float(np.linalg.norm(np.maximum(q, 0.0)) + min(q.max(), 0.0))

    def bounds(self) -> tuple[Vec3, float] | None:
        return self.center, float(np.linalg.norm(self.half_extents))


@dataclass(frozen=True)
class Cylinder:
    """Solid capped cylinder around the local y axis (``radius``, ``half_height``)."""

    center: Vec3
    rotation: Mat3
    radius: float
    half_height: float
    material: Material

    def distance(self) -> float:
        """Exact signed distance (m) from the rig centre (negative inside)."""
        p = _local(self.center, self.rotation)
        q = np.array([math.hypot(p[0], p[2]) - self.radius, abs(p[1]) - self.half_height])
        return float(np.linalg.norm(np.maximum(q, 0.0)) + min(q.max(), 0.0))

    def bounds(self) -> tuple[Vec3, float] | None:
        return self.center, math.hypot(self.radius, self.half_height)


@dataclass(frozen=True)
class Plane:
    """Infinite one-sided plane through ``point``; ``normal`` (unit) points to the visible side, the rig's."""

    point: Vec3
    normal: Vec3
    material: Material

    def distance(self) -> float:
        """Signed distance (m) of the rig centre in front of the plane."""
        return float(-np.dot(self.point, self.normal))

    def bounds(self) -> tuple[Vec3, float] | None:
        return None


@dataclass(frozen=True)
class EnclosingSphere:
    """A sphere around the rig seen from inside (a textured background at finite depth)."""

    center: Vec3
    radius: float
    material: Material

    def distance(self) -> float:
        """Distance (m) from the rig centre to the (inner) surface; negative if the centre is outside."""
        return self.radius - float(np.linalg.norm(self.center))

    def bounds(self) -> tuple[Vec3, float] | None:
        return None


Primitive = Sphere | Ellipsoid | Box | Cylinder | Plane | EnclosingSphere


@dataclass(frozen=True)
class Scene:
    """One frame's world.

    Attributes:
        primitives: the geometry; a primitive's index is its id (and its material's).
        lighting: view-independent light.
        sky: colour of rays to infinity (None: black).
        min_depth: the preset's minimum depth (m); every surface is at least this far from the rig centre.
        preset: the preset name.
    """

    primitives: tuple[Primitive, ...]
    lighting: Lighting
    sky: Sky | None
    min_depth: float
    preset: str

    def validate(self) -> None:
        """Raise ValueError if some primitive comes closer than ``min_depth`` or contains the rig centre."""
        for i, prim in enumerate(self.primitives):
            d = prim.distance()
            if not d >= self.min_depth:
                raise ValueError(
                    f"{self.preset}: primitive {i} ({type(prim).__name__}) is {d:.3f} m from the rig centre, "
                    f"closer than the minimum depth {self.min_depth} m"
                )


# ---------------------------------------------------------------------------------------------------------------
# Random helpers


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    return _unit(rng.normal(size=3))


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (from a random unit quaternion)."""
    w, x, y, z = _unit(rng.normal(size=4))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rot_y(angle: float) -> np.ndarray:
    """Rotation about the (downward) y axis by ``angle`` rad."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _hsv(h: float, s: float, v: float) -> Vec3:
    return _vec(colorsys.hsv_to_rgb(h % 1.0, min(max(s, 0.0), 1.0), min(max(v, 0.0), 1.0)))


def _palette(rng: np.random.Generator, sat: tuple[float, float] = (0.2, 0.85), val: tuple[float, float] = (0.35, 0.95),
             hue: float | None = None, hue_spread: float = 0.25) -> tuple[Vec3, Vec3]:
    """Two related colours: a random hue (or ``hue``) and a neighbour, of different value."""
    h = rng.uniform() if hue is None else hue
    a = _hsv(h, rng.uniform(*sat), rng.uniform(*val))
    b = _hsv(h + rng.uniform(-hue_spread, hue_spread), rng.uniform(*sat), rng.uniform(*val))
    return a, b


def base_frequency(distance: float) -> float:
    """Base frequency (cycles/m) whose period spans :data:`BASE_PERIOD_PX` design pixels at ``distance`` m."""
    return 1.0 / (BASE_PERIOD_PX * max(distance, 0.3) * DESIGN_PIXEL_ANGLE)


def random_material(
    rng: np.random.Generator,
    distance: float,
    colors: tuple[Vec3, Vec3] | None = None,
    frame: np.ndarray | None = None,
    contrast: tuple[float, float] = (0.6, 1.2),
    mosaic_p: float = 0.5,
    stripes_p: float = 0.3,
    cell_px: tuple[float, float] = (5.0, 16.0),
    period_px: tuple[float, float] = (8.0, 24.0),
) -> Material:
    """A random solid texture designed to be seen from about ``distance`` m (see :func:`base_frequency`).

    Args:
        colors: the palette; random if None.
        frame: texture-frame rotation (rig -> texture); random if None (tiles/stripes then run at random angles).
        contrast: range of the luminance contrast.
        mosaic_p, stripes_p: probabilities of adding a cell mosaic / stripes.
        cell_px, period_px: mosaic cell size and stripe period in design pixels at ``distance``.
    """
    px = max(distance, 0.3) * DESIGN_PIXEL_ANGLE
    a, b = colors if colors is not None else _palette(rng)
    rot = _random_rotation(rng) if frame is None else frame
    return Material(
        color_a=a,
        color_b=b,
        frequency=base_frequency(distance) * float(rng.uniform(0.7, 1.4)),
        contrast=float(rng.uniform(*contrast)),
        mosaic=float(rng.uniform(0.4, 1.0)) if rng.uniform() < mosaic_p else 0.0,
        cell_size=float(px * rng.uniform(*cell_px)),
        stripes=float(rng.uniform(0.3, 0.9)) if rng.uniform() < stripes_p else 0.0,
        stripe_period=float(px * rng.uniform(*period_px)),
        frame=_mat(rot),
        offset=_vec(rng.uniform(-50.0, 50.0, 3)),  # small enough for float32 lattice hashing
    )


def rotate_primitive(prim: Primitive, rot: np.ndarray) -> Primitive:
    """The primitive (and its texture) rotated about the rig centre by ``rot`` [3, 3]."""
    mat = prim.material
    # q = F p must stay the same texture coordinate for the rotated point R p: F' = F R^T.
    new_mat = replace(mat, frame=_mat(np.asarray(mat.frame).reshape(3, 3) @ rot.T))
    if isinstance(prim, Plane):
        return replace(prim, point=_vec(rot @ prim.point), normal=_vec(rot @ prim.normal), material=new_mat)
    if isinstance(prim, (Sphere, EnclosingSphere)):
        return replace(prim, center=_vec(rot @ prim.center), material=new_mat)
    return replace(
        prim,
        center=_vec(rot @ prim.center),
        rotation=_mat(rot @ np.asarray(prim.rotation).reshape(3, 3)),
        material=new_mat,
    )


# ---------------------------------------------------------------------------------------------------------------
# omnithings: random objects all around


def _random_object(rng: np.random.Generator, center: np.ndarray, bound: float, distance: float) -> Primitive:
    """A random sphere/ellipsoid/box/cylinder centred at ``center`` whose bounding sphere has radius ``bound``."""
    mat = random_material(rng, distance / OBJECT_TEXTURE_ZOOM, contrast=(1.0, 1.5), mosaic_p=0.9, stripes_p=0.4)
    rot = _random_rotation(rng)
    kind = rng.choice(4, p=[0.22, 0.2, 0.36, 0.22])
    if kind == 0:
        return Sphere(_vec(center), float(bound), mat)
    if kind == 1:
        radii = bound * np.array([1.0, rng.uniform(0.3, 1.0), rng.uniform(0.3, 1.0)])
        return Ellipsoid(_vec(center), _mat(rot), _vec(radii), mat)
    if kind == 2:
        half = _unit(rng.uniform(0.2, 1.0, 3)) * bound
        return Box(_vec(center), _mat(rot), _vec(half), mat)
    angle = rng.uniform(0.3, 1.25)
    return Cylinder(_vec(center), _mat(rot), float(bound * math.cos(angle)), float(bound * math.sin(angle)), mat)


#: Angular pitch (rad, ~46 deg) of the omnithings layout's direction cells; an object fits inside its cell. Objects
#: this large span ~16 px of the main job's 32x128 panorama, so that object boundaries (where a 16x64 estimate,
#: upsampled, must err) hold a small part of the error and a short CPU training can learn to match.
OMNITHINGS_CELL = 0.8
#: An object spans about one base period of a material made for its distance: its texture is this many times finer,
#: so that it carries matchable detail down to the 1/8 scale (4x finer faded out there under the band limit).
OBJECT_TEXTURE_ZOOM = 2.0
#: The same for the background sphere, whose gaps between objects are larger than an object: with textures made
#: for its own distance it stays textured at the 1/8 scale (4x finer left it blank there, so it matched nowhere).
BACKGROUND_TEXTURE_ZOOM = 1.0
#: Latitude (rad) up to which the cells tile the sphere densely; beyond it only a few objects are placed.
OMNITHINGS_BAND = 0.9


def _cell_directions(rng: np.random.Generator) -> list[np.ndarray]:
    """Jittered-offset cell centres (unit directions) tiling the band +-OMNITHINGS_BAND, OMNITHINGS_CELL apart.

    Rows of latitude at the cell pitch, each with a random azimuth offset and as many cells as fit at its latitude.
    """
    cells = []
    rows = round(2 * OMNITHINGS_BAND / OMNITHINGS_CELL)
    for r in range(rows):
        lat = -OMNITHINGS_BAND + (r + 0.5) * (2 * OMNITHINGS_BAND / rows)
        count = max(1, int(2 * math.pi * math.cos(lat) / OMNITHINGS_CELL))
        offset = rng.uniform(0.0, 2 * math.pi)
        for c in range(count):
            az = offset + 2 * math.pi * c / count
            cells.append(np.array([math.cos(lat) * math.sin(az), math.sin(lat), math.cos(lat) * math.cos(az)]))
    return cells


def _omnithings_geometry(rng: np.random.Generator, min_depth: float) -> list[Primitive]:
    radius = float(rng.uniform(16.0, 32.0))
    bg_center = rng.normal(size=3) * 0.8
    inner = radius - float(np.linalg.norm(bg_center))  # distance to the background from the rig centre, at least
    bg = EnclosingSphere(
        _vec(bg_center), radius,
        random_material(rng, radius / BACKGROUND_TEXTURE_ZOOM, contrast=(1.0, 1.5), mosaic_p=0.9, stripes_p=0.2),
    )
    prims: list[Primitive] = [bg]
    near = min_depth * DEPTH_MARGIN
    far = 0.55 * inner
    # One object per direction cell, each within its cell as seen from the rig centre: objects cover most of the
    # +-45 deg band the network sees (as in OmniThings, so a constant prediction is far off) but seldom stand in
    # front of one another, so most pixels are seen by every camera that looks their way (stacked random objects
    # occlude so much that a short CPU training learns no stereo from them).
    half = 0.5 * OMNITHINGS_CELL  # angular half-size of a cell (rad)
    for direction in _cell_directions(rng):
        if rng.uniform() < 0.15:  # some cells show the background
            continue
        # Uniform in inverse depth: every part of the sweep's index range gets objects.
        d_near = 1.0 / rng.uniform(1.0 / far, 1.0 / near)
        jitter = _unit(direction + rng.normal(size=3) * 0.15 * half)
        # The bounding sphere a little wider than the cell: the solids inside it fill much less than it.
        ang = half * rng.uniform(1.0, 1.4)
        bound = d_near * math.sin(ang) / max(1.0 - math.sin(ang), 1e-3)
        bound = min(bound, 0.45 * (inner - 0.5 - d_near))
        center = jitter * (d_near + bound)
        prims.append(_random_object(rng, center, bound, d_near + bound))
    # Objects above and below the band, seen by the fisheyes beyond the panorama's +-45 deg: 4-8 random
    # directions, of which those inside the band are dropped (about one object per scene is kept).
    for _ in range(int(rng.integers(4, 9))):
        direction = _random_direction(rng)
        d_near = 1.0 / rng.uniform(1.0 / far, 1.0 / near)
        bound = min(d_near * rng.uniform(0.15, 0.5), 0.45 * (inner - 0.5 - d_near))
        if abs(direction[1]) < math.sin(OMNITHINGS_BAND):
            continue
        prims.append(_random_object(rng, direction * (d_near + bound), bound, d_near + bound))
    return prims


def _omnithings_lighting(rng: np.random.Generator) -> tuple[Lighting, Sky | None]:
    sun = _random_direction(rng)
    sun[1] = -abs(sun[1]) if rng.uniform() < 0.8 else sun[1]  # mostly from above
    tint = rng.uniform(0.85, 1.0, 3)
    amb = rng.uniform(0.3, 0.6)
    return (
        Lighting(
            sun_direction=_vec(_unit(sun)),
            sun_color=_vec(tint * rng.uniform(0.35, 0.8)),
            ambient_sky=_vec(tint * amb),
            ambient_ground=_vec(tint * amb * rng.uniform(0.6, 0.95)),
        ),
        Sky(),
    )


# ---------------------------------------------------------------------------------------------------------------
# omnihouse: rooms with furniture


@dataclass(frozen=True)
class _Room:
    """Walls of a room in rig coordinates: x in [x0, x1], z in [z0, z1], floor at y = floor, ceiling at y = ceil."""

    x0: float
    x1: float
    z0: float
    z1: float
    floor: float
    ceil: float

    def contains(self, prim: Primitive, tol: float = 0.02) -> bool:
        """Whether the primitive's oriented bounding box lies inside the room (within ``tol`` m)."""
        if isinstance(prim, Sphere):
            half, rot = np.full(3, prim.radius), np.eye(3)
        elif isinstance(prim, Box):
            half, rot = np.asarray(prim.half_extents), np.asarray(prim.rotation).reshape(3, 3)
        elif isinstance(prim, Ellipsoid):
            half, rot = np.asarray(prim.radii), np.asarray(prim.rotation).reshape(3, 3)
        elif isinstance(prim, Cylinder):
            half = np.array([prim.radius, prim.half_height, prim.radius])
            rot = np.asarray(prim.rotation).reshape(3, 3)
        else:
            return False
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        pts = np.asarray(prim.center) + (signs * half) @ rot.T
        lo = np.array([self.x0, self.ceil, self.z0]) - tol
        hi = np.array([self.x1, self.floor, self.z1]) + tol
        return bool(np.all(pts >= lo) and np.all(pts <= hi))


def _furniture(rng: np.random.Generator, room: _Room) -> list[Primitive]:
    """One random piece of furniture (possibly several primitives)."""
    kind = rng.choice(7, p=[0.22, 0.16, 0.14, 0.1, 0.16, 0.12, 0.1])
    yaw = rng.uniform(0.0, 2.0 * math.pi)
    x = rng.uniform(room.x0, room.x1)
    z = rng.uniform(room.z0, room.z1)
    fl = room.floor
    height = room.floor - room.ceil
    wall = int(rng.integers(4))
    # A point on a wall and the wall's yaw (local x along the wall, local z into the room).
    if wall == 0:
        wx, wz, wyaw = room.x0, z, math.pi / 2
    elif wall == 1:
        wx, wz, wyaw = room.x1, z, -math.pi / 2
    elif wall == 2:
        wx, wz, wyaw = x, room.z0, 0.0
    else:
        wx, wz, wyaw = x, room.z1, math.pi
    wall_rot = _rot_y(wyaw)
    inward = wall_rot @ np.array([0.0, 0.0, 1.0])

    def mat(distance: float = 3.0, **kw: object) -> Material:
        return random_material(rng, distance, **kw)  # type: ignore[arg-type]

    if kind == 0:  # cabinet / wardrobe / shelf against a wall
        half = np.array([rng.uniform(0.3, 1.0), rng.uniform(0.4, 1.1), rng.uniform(0.2, 0.35)])
        c = np.array([wx, fl - half[1], wz]) + inward * (half[2] + 0.01)
        return [Box(_vec(c), _mat(wall_rot), _vec(half), mat(frame=wall_rot.T, mosaic_p=0.6))]
    if kind == 1:  # table: top and four legs
        top = np.array([rng.uniform(0.35, 0.9), 0.025, rng.uniform(0.3, 0.6)])
        h = rng.uniform(0.45, 0.8)
        rot = _rot_y(yaw)
        c = np.array([x, fl - h, z])
        leg_mat = mat(mosaic_p=0.0)
        parts: list[Primitive] = [Box(_vec(c), _mat(rot), _vec(top), mat(frame=rot.T))]
        for sx in (-1, 1):
            for sz in (-1, 1):
                off = rot @ np.array([sx * (top[0] - 0.05), 0.0, sz * (top[2] - 0.05)])
                leg = np.array([x, fl - h / 2, z]) + off
                parts.append(Box(_vec(leg), _mat(rot), _vec([0.03, h / 2 - 0.02, 0.03]), leg_mat))
        return parts
    if kind == 2:  # bed / sofa: low wide box
        half = np.array([rng.uniform(0.5, 1.0), rng.uniform(0.2, 0.4), rng.uniform(0.4, 1.0)])
        rot = _rot_y(yaw)
        return [Box(_vec([x, fl - half[1], z]), _mat(rot), _vec(half), mat(frame=rot.T, mosaic_p=0.3, stripes_p=0.5))]
    if kind == 3:  # pillar
        r = rng.uniform(0.12, 0.35)
        return [Cylinder(_vec([x, (room.floor + room.ceil) / 2, z]), _IDENTITY, float(r), float(height / 2 - 0.005),
                         mat(stripes_p=0.5))]
    if kind == 4:  # picture on a wall
        half = np.array([rng.uniform(0.25, 0.8), rng.uniform(0.2, 0.6), 0.02])
        y = room.ceil + rng.uniform(0.3, 0.55) * height
        c = np.array([wx, y, wz]) + inward * 0.03
        return [Box(_vec(c), _mat(wall_rot), _vec(half), mat(contrast=(1.0, 1.4), mosaic_p=0.7))]
    if kind == 5:  # door
        half = np.array([rng.uniform(0.4, 0.5), min(1.02, height / 2 - 0.05), 0.03])
        c = np.array([wx, fl - half[1], wz]) + inward * 0.04
        return [Box(_vec(c), _mat(wall_rot), _vec(half), mat(frame=wall_rot.T, stripes_p=0.6, mosaic_p=0.2))]
    # lamp / ball / pouf: a sphere or ellipsoid on the floor, or a hanging one
    r = rng.uniform(0.15, 0.4)
    radii = r * np.array([1.0, rng.uniform(0.5, 1.0), rng.uniform(0.5, 1.0)])
    on_floor = rng.uniform() < 0.6
    y = fl - radii[1] if on_floor else room.ceil + rng.uniform(0.35, 0.7) * height
    if rng.uniform() < 0.5:
        return [Sphere(_vec([x, fl - r if on_floor else y, z]), float(r), mat())]
    return [Ellipsoid(_vec([x, y, z]), _mat(_rot_y(yaw)), _vec(radii), mat())]


def _omnihouse_geometry(rng: np.random.Generator, min_depth: float) -> list[Primitive]:
    near = min_depth * DEPTH_MARGIN + 0.05
    size_x, size_z = rng.uniform(4.0, 9.0), rng.uniform(4.0, 10.0)
    floor = rng.uniform(near, max(near + 0.1, 1.55))
    ceil = -rng.uniform(near + 0.1, max(near + 0.3, 2.1))
    cx = rng.uniform(-(size_x / 2 - near), size_x / 2 - near)
    cz = rng.uniform(-(size_z / 2 - near), size_z / 2 - near)
    room = _Room(cx - size_x / 2, cx + size_x / 2, cz - size_z / 2, cz + size_z / 2, floor, ceil)
    wall_hue = rng.uniform()
    floor_mat = random_material(rng, floor + 1.0, colors=_palette(rng, sat=(0.2, 0.6), val=(0.3, 0.7), hue=rng.uniform(0.03, 0.12)),
                                frame=_rot_x(math.pi / 2) @ _rot_y(rng.uniform(0, math.pi)), mosaic_p=0.6, stripes_p=0.5)
    ceil_mat = random_material(rng, -ceil + 1.0, colors=_palette(rng, sat=(0.0, 0.15), val=(0.7, 0.95)),
                               contrast=(0.4, 0.8), mosaic_p=0.3, stripes_p=0.2)
    prims: list[Primitive] = [
        Plane((0.0, floor, 0.0), (0.0, -1.0, 0.0), floor_mat),
        Plane((0.0, ceil, 0.0), (0.0, 1.0, 0.0), ceil_mat),
    ]
    walls = [((room.x0, 0.0, 0.0), (1.0, 0.0, 0.0), math.pi / 2), ((room.x1, 0.0, 0.0), (-1.0, 0.0, 0.0), math.pi / 2),
             ((0.0, 0.0, room.z0), (0.0, 0.0, 1.0), 0.0), ((0.0, 0.0, room.z1), (0.0, 0.0, -1.0), 0.0)]
    for point, normal, yaw in walls:
        dist = abs(float(np.dot(point, normal)))
        colors = _palette(rng, sat=(0.05, 0.5), val=(0.5, 0.95), hue=wall_hue + rng.uniform(-0.08, 0.08))
        # Texture frame aligned with the wall: stripes run vertically or horizontally, tiles sit square.
        frame = (_rot_z(math.pi / 2) if rng.uniform() < 0.5 else np.eye(3)) @ _rot_y(yaw).T
        prims.append(Plane(point, normal, random_material(rng, dist + 1.0, colors=colors, frame=frame,
                                                          mosaic_p=0.5, stripes_p=0.5)))
    target = int(rng.integers(5, 12))
    placed = 0
    for _ in range(target * 8):
        if placed >= target:
            break
        parts = _furniture(rng, room)
        if all(p.distance() >= near and room.contains(p) for p in parts):
            prims.extend(parts)
            placed += 1
    return prims


def _omnihouse_lighting(rng: np.random.Generator) -> tuple[Lighting, Sky | None]:
    sun = _unit(np.array([rng.uniform(-0.6, 0.6), -1.0, rng.uniform(-0.6, 0.6)]))
    warm = np.array([1.0, rng.uniform(0.88, 0.98), rng.uniform(0.75, 0.92)])
    amb = rng.uniform(0.4, 0.65)
    return (
        Lighting(
            sun_direction=_vec(sun),
            sun_color=_vec(warm * rng.uniform(0.25, 0.55)),
            ambient_sky=_vec(warm * amb * 0.85),
            ambient_ground=_vec(warm * amb),  # ceilings and undersides get light bounced off the floor
        ),
        Sky(),
    )


# ---------------------------------------------------------------------------------------------------------------
# street family: sunny / cloudy / sunset share geometry


def _street_geometry(rng: np.random.Generator, min_depth: float) -> list[Primitive]:
    near = min_depth * DEPTH_MARGIN
    road_y = rng.uniform(max(1.8, near + 0.05), 2.3)  # camera height above the road
    half_road = rng.uniform(3.5, 6.5)
    lateral = rng.uniform(-0.45, 0.45) * half_road  # the rig's lane offset, applied as -x to everything
    walk = rng.uniform(1.5, 3.5)
    curb = 0.15
    extent = rng.uniform(70.0, 130.0)
    prims: list[Primitive] = []
    asphalt = random_material(rng, road_y * 2.5, colors=_palette(rng, sat=(0.0, 0.1), val=(0.2, 0.42)),
                              contrast=(0.5, 0.9), mosaic_p=0.25, stripes_p=0.0)
    prims.append(Plane((0.0, road_y, 0.0), (0.0, -1.0, 0.0), asphalt))
    for side in (-1.0, 1.0):
        # Sidewalk slab from the road edge outwards, square paving aligned with the street.
        x_in = side * half_road - lateral
        c = np.array([x_in + side * walk / 2, road_y - curb / 2, 0.0])
        walk_mat = random_material(rng, half_road + 2.0, colors=_palette(rng, sat=(0.0, 0.2), val=(0.45, 0.75)),
                                   frame=np.eye(3), mosaic_p=0.9, stripes_p=0.0, cell_px=(6.0, 12.0))
        prims.append(Box(_vec(c), _IDENTITY, _vec([walk / 2, curb / 2, extent]), walk_mat))
        # Building blocks along the sidewalk, with gaps (side streets) now and then.
        front = side * (half_road + walk) - lateral
        z = -extent
        while z < extent:
            width = rng.uniform(6.0, 24.0)
            if rng.uniform() < 0.12:
                z += rng.uniform(3.0, 10.0)
                continue
            setback = rng.uniform(0.0, 2.5)
            depth = rng.uniform(8.0, 18.0)
            height = rng.uniform(5.0, 35.0)
            center = np.array([front + side * (setback + depth / 2), road_y - height / 2, z + width / 2])
            lateral_dist = abs(front) + setback
            # Facade texture in the facade's own frame: stripes = storeys, mosaic = window grid.
            facade = random_material(
                rng, lateral_dist + 4.0, colors=_palette(rng, sat=(0.05, 0.6), val=(0.35, 0.9)),
                frame=np.eye(3), contrast=(0.5, 1.0), mosaic_p=0.85, stripes_p=0.6, cell_px=(5.0, 12.0),
                period_px=(10.0, 24.0),
            )
            prims.append(Box(_vec(center), _IDENTITY, _vec([depth / 2, height / 2, width / 2 - 0.05]), facade))
            z += width
        # Poles and trees on the sidewalk.
        # Only within 60 m: farther poles are thinner than a tenth of a pixel at the default scale (aliasing, cost).
        zp = -POLE_REACH + rng.uniform(0.0, 15.0)
        while zp < POLE_REACH:
            x = side * (half_road + rng.uniform(0.4, 0.8)) - lateral
            if rng.uniform() < 0.6:
                h = rng.uniform(4.0, 8.0)
                pole = Cylinder(_vec([x, road_y - curb - h / 2, zp]), _IDENTITY, float(rng.uniform(0.07, 0.16)),
                                float(h / 2), random_material(rng, 5.0, colors=_palette(rng, sat=(0.0, 0.3), val=(0.25, 0.6))))
                if pole.distance() >= near:
                    prims.append(pole)
            else:
                trunk_h = rng.uniform(1.8, 3.0)
                trunk = Cylinder(_vec([x, road_y - curb - trunk_h / 2, zp]), _IDENTITY, float(rng.uniform(0.1, 0.2)),
                                 float(trunk_h / 2), random_material(rng, 5.0, colors=_palette(rng, hue=0.07, sat=(0.3, 0.6), val=(0.2, 0.45))))
                r = rng.uniform(1.0, 2.2)
                crown_c = [x, road_y - curb - trunk_h - r * 0.8, zp]
                crown = Ellipsoid(_vec(crown_c), _mat(_rot_y(rng.uniform(0, math.pi))),
                                  _vec([r, r * rng.uniform(0.7, 1.0), r * rng.uniform(0.8, 1.0)]),
                                  random_material(rng, 6.0, colors=_palette(rng, hue=rng.uniform(0.2, 0.35), sat=(0.4, 0.8), val=(0.25, 0.6)),
                                                  mosaic_p=0.7))
                if trunk.distance() >= near and crown.distance() >= near:
                    prims.extend([trunk, crown])
            zp += rng.uniform(8.0, 25.0)
    # Cars on the road: a body and a cabin, kept apart from each other and from the rig.
    cars: list[tuple[float, float]] = []
    for _ in range(int(rng.integers(2, 10))):
        for _attempt in range(10):
            x = rng.uniform(-half_road + 1.1, half_road - 1.1) - lateral
            z = rng.uniform(-45.0, 45.0)
            if any(abs(x - cx) < 2.2 and abs(z - cz) < 5.2 for cx, cz in cars):
                continue
            yaw = rng.normal(0.0, 0.08) + (math.pi if rng.uniform() < 0.5 else 0.0)
            rot = _rot_y(yaw)
            half = np.array([rng.uniform(0.8, 1.0), rng.uniform(0.45, 0.6), rng.uniform(1.9, 2.4)])
            body_c = np.array([x, road_y - 0.25 - half[1], z])
            cab_half = np.array([half[0] * 0.85, rng.uniform(0.3, 0.4), half[2] * rng.uniform(0.45, 0.6)])
            cab_c = body_c + rot @ np.array([0.0, -(half[1] + cab_half[1]), rng.uniform(-0.3, 0.3)])
            paint = _palette(rng, sat=(0.3, 1.0), val=(0.3, 0.95), hue_spread=0.05)
            body = Box(_vec(body_c), _mat(rot), _vec(half), random_material(rng, 6.0, colors=paint, frame=rot.T, contrast=(0.4, 0.8)))
            cab = Box(_vec(cab_c), _mat(rot), _vec(cab_half), random_material(rng, 6.0, colors=_palette(rng, sat=(0.0, 0.3), val=(0.1, 0.4)), frame=rot.T))
            if body.distance() >= near and cab.distance() >= near:
                prims.extend([body, cab])
                cars.append((x, z))
                break
    # A random heading and a slight tilt of the vehicle carrying the rig.
    rot = _rot_y(rng.uniform(0.0, 2.0 * math.pi)) @ _rot_x(rng.normal(0.0, 0.02)) @ _rot_z(rng.normal(0.0, 0.02))
    return [rotate_primitive(p, rot) for p in prims]


def _sun_azimuth(rng: np.random.Generator) -> np.ndarray:
    """A random horizontal unit vector: the sun's azimuth."""
    az = rng.uniform(0.0, 2.0 * math.pi)
    return np.array([math.cos(az), 0.0, math.sin(az)])


def _sun(horizontal: np.ndarray, elevation_deg: float) -> Vec3:
    e = math.radians(elevation_deg)
    return _vec(horizontal * math.cos(e) + np.array([0.0, -math.sin(e), 0.0]))


def _sunny_lighting(rng: np.random.Generator) -> tuple[Lighting, Sky | None]:
    horiz = _sun_azimuth(rng)
    sun = _sun(horiz, rng.uniform(30.0, 65.0))
    return (
        Lighting(sun, _vec(np.array([1.0, 0.96, 0.88]) * rng.uniform(0.7, 0.9)),
                 _vec(np.array([0.5, 0.56, 0.66]) * rng.uniform(0.9, 1.1)), (0.38, 0.36, 0.33)),
        Sky(zenith=(0.22, 0.42, 0.82), horizon=(0.72, 0.83, 0.95), ground=(0.35, 0.33, 0.3),
            glow_color=(1.0, 0.95, 0.8), glow_power=64.0, cloud_color=(0.97, 0.97, 0.98),
            clouds=float(rng.uniform(0.05, 0.35)), cloud_scale=1.6),
    )


def _cloudy_lighting(rng: np.random.Generator) -> tuple[Lighting, Sky | None]:
    horiz = _sun_azimuth(rng)
    sun = _sun(horiz, rng.uniform(50.0, 85.0))
    grey = rng.uniform(0.85, 1.0)
    return (
        Lighting(sun, _vec(np.array([0.9, 0.9, 0.93]) * rng.uniform(0.12, 0.25)),
                 _vec(np.array([0.66, 0.68, 0.72]) * grey), _vec(np.array([0.48, 0.48, 0.5]) * grey)),
        Sky(zenith=(0.58, 0.6, 0.64), horizon=(0.76, 0.77, 0.79), ground=(0.4, 0.4, 0.41),
            glow_color=(0.15, 0.15, 0.15), glow_power=4.0, cloud_color=(0.5, 0.52, 0.56),
            clouds=float(rng.uniform(0.6, 0.9)), cloud_scale=1.2),
    )


def _sunset_lighting(rng: np.random.Generator) -> tuple[Lighting, Sky | None]:
    horiz = _sun_azimuth(rng)
    sun = _sun(horiz, rng.uniform(2.0, 10.0))
    return (
        Lighting(sun, _vec(np.array([1.0, 0.55, 0.28]) * rng.uniform(0.8, 1.0)),
                 _vec(np.array([0.38, 0.3, 0.48]) * rng.uniform(0.9, 1.1)), (0.28, 0.2, 0.17)),
        Sky(zenith=(0.14, 0.17, 0.42), horizon=(0.98, 0.56, 0.3), ground=(0.25, 0.18, 0.16),
            glow_color=(1.0, 0.6, 0.3), glow_power=12.0, cloud_color=(0.85, 0.45, 0.45),
            clouds=float(rng.uniform(0.15, 0.45)), cloud_scale=1.4),
    )


# ---------------------------------------------------------------------------------------------------------------
# Registry


@dataclass(frozen=True)
class Preset:
    """A dataset preset.

    Attributes:
        name: the ``--preset`` value.
        family: presets of one family share geometry for a given seed and frame.
        min_depth: the sweep's minimum depth (m), written to config.yaml; the geometry respects it.
        geometry: ``(rng, min_depth) -> primitives``.
        lighting: ``rng -> (lighting, sky)``.
        description: one line for ``--help``.
    """

    name: str
    family: str
    min_depth: float
    geometry: Callable[[np.random.Generator, float], list[Primitive]]
    lighting: Callable[[np.random.Generator], tuple[Lighting, Sky | None]]
    description: str


PRESETS: dict[str, Preset] = {
    "omnithings": Preset("omnithings", "omnithings", 1.0, _omnithings_geometry, _omnithings_lighting,
                         "random objects all around inside a textured background sphere"),
    "omnihouse": Preset("omnihouse", "omnihouse", 1.0, _omnihouse_geometry, _omnihouse_lighting,
                        "furnished rooms"),
    "sunny": Preset("sunny", "street", 1.65, _street_geometry, _sunny_lighting, "street under a clear sky"),
    "cloudy": Preset("cloudy", "street", 1.65, _street_geometry, _cloudy_lighting, "street under overcast sky"),
    "sunset": Preset("sunset", "street", 1.65, _street_geometry, _sunset_lighting, "street at sunset"),
}


def _code(text: str) -> int:
    """A stable 32-bit code of a name (``hash()`` is salted per process)."""
    return zlib.crc32(text.encode("utf-8"))


def make_scene(preset: str, seed: int, frame: int, min_depth: float | None = None) -> Scene:
    """The scene of one frame.

    Args:
        preset: a key of :data:`PRESETS`.
        seed: non-negative dataset seed.
        frame: frame number (1-based in the written datasets; any non-negative integer works).
        min_depth: override of the preset's minimum depth (m).

    Returns:
        The validated scene; the same arguments always give the same scene.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    if seed < 0 or frame < 0:
        raise ValueError(f"seed and frame must be non-negative, got seed={seed}, frame={frame}")
    p = PRESETS[preset]
    depth = p.min_depth if min_depth is None else float(min_depth)
    geo_rng = np.random.default_rng([seed, _code(p.family), frame, 0])
    light_rng = np.random.default_rng([seed, _code(p.name), frame, 1])
    prims = tuple(p.geometry(geo_rng, depth))
    lighting, sky = p.lighting(light_rng)
    scene = Scene(prims, lighting, sky, depth, p.name)
    scene.validate()
    return scene
