"""Exact ray casting of analytic scenes through the calibrated fisheye rig, and the ground-truth panorama.

Rays are grouped into tiles (8x8 pixels with all their subsamples) that share an origin; each tile carries its
bounding cone. A primitive is intersected only with the tiles whose cone meets one of its culling spheres (its
bounding sphere, or those of sub-boxes for long/large primitives near the rig) and whose current farthest hit lies
beyond the primitive's nearest possible distance (primitives go nearest first), so the cost grows with what each
ray can see rather than with rays x primitives; the result is identical to testing every ray against every
primitive. Every intersection is closed-form (per-ray nearest
hit, no marching), so depths are exact to floating point: float64 for the ground truth, float32 for image rays.

Images: every fisheye pixel inside the FoV casts 4 rotated-grid subsample rays (``supersample=2``; a regular n x n
grid for n >= 3) from the camera centre (``pixel_to_ray`` then ``cam2rig``). Where all subsamples hit one primitive,
the pixel is textured once at their mean hit point (textures are band-limited, see
:mod:`~romnistereo.synth.textures`); elsewhere (object edges) each subsample is shaded and the colours averaged.
Pixels outside the FoV are black.

Ground truth: the rays of the equirectangular panorama (``spherical_rays(W/2, W, 90)``: full sphere) from the rig
centre, one per pixel; inverse depth ``1 / distance`` in 1/m, 0 where a ray hits nothing.

Layout: ray directions are stored component-major, [T, 3, S], so that each coordinate is a contiguous [T, S] plane
(strided [..., 3] views make every elementwise kernel several times slower on CPU).

Determinism: only elementwise operations, unique-index scatters and fixed-order sums (no BLAS, no atomics), so the
output is bit-identical for any number of threads or worker processes.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TypeVar

import numpy as np
import torch

from romnistereo.geometry.ocam import OcamCamera
from romnistereo.geometry.rig import Rig
from romnistereo.geometry.sweep import spherical_rays
from romnistereo.synth.scenes import Box, Cylinder, Ellipsoid, EnclosingSphere, Plane, Primitive, Scene, Sphere
from romnistereo.synth.textures import Appearance, MaterialTable, WaveBank

_INF = float("inf")
#: Hits closer than this along a ray are ignored (rays start outside every solid).
_T_EPS = 1e-6
#: Rotated-grid subsample offsets (pixels) of ``supersample=2``: better edge coverage than a 2x2 square grid.
_RGSS = ((-0.125, -0.375), (0.375, -0.125), (0.125, 0.375), (-0.375, 0.125))


def subsample_offsets(supersample: int) -> list[tuple[float, float]]:
    """Subpixel ``(dx, dy)`` offsets (pixels) for ``supersample`` (1: centre, 2: rotated grid, n: n x n grid)."""
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    if supersample == 1:
        return [(0.0, 0.0)]
    if supersample == 2:
        return list(_RGSS)
    step = 1.0 / supersample
    return [((i + 0.5) * step - 0.5, (j + 0.5) * step - 0.5) for j in range(supersample) for i in range(supersample)]


@dataclass(frozen=True)
class RayTiles:
    """Rays in tiles of ``S`` rays that share one origin.

    Attributes:
        origins: [T, 3] tile origins (m, rig frame).
        dirs: [T, 3, S] unit directions, component-major; padding rays repeat the tile's axis (masked later).
        inv_dirs: [T, 3, S] ``1 / dirs`` (+-inf for zero components), reused by axis-aligned boxes.
        axis: [T, 3] unit axis of each tile's bounding cone.
        half_angle: [T] half-angle (rad) of the bounding cone.
        pixel_index: [T, P] flat index of each tile pixel in the output (``-1`` for padding / outside the FoV);
            pixel ``p`` owns the rays ``p * K .. p * K + K - 1`` (``K = S // P`` samples per pixel).
    """

    origins: torch.Tensor
    dirs: torch.Tensor
    inv_dirs: torch.Tensor
    axis: torch.Tensor
    half_angle: torch.Tensor
    pixel_index: torch.Tensor

    @property
    def samples_per_pixel(self) -> int:
        return self.dirs.shape[2] // self.pixel_index.shape[1]

    @classmethod
    def from_grid(cls, dirs: torch.Tensor, valid: torch.Tensor, origin: torch.Tensor, tile: int = 8,
                  index_offset: int = 0, dtype: torch.dtype = torch.float32) -> "RayTiles":
        """Tile an image of rays.

        Args:
            dirs: [H, W, K, 3] unit directions (K samples per pixel), float64.
            valid: [H, W] bool, pixels to render.
            origin: [3] common origin (m).
            tile: tile edge in pixels.
            index_offset: added to the flat pixel indices (to stack several images in one output).
            dtype: dtype of the stored rays.
        """
        h, w, k, _ = dirs.shape
        ph, pw = -h % tile, -w % tile
        d = torch.nn.functional.pad(dirs.permute(2, 3, 0, 1), (0, pw, 0, ph)).permute(2, 3, 0, 1)
        v = torch.nn.functional.pad(valid.to(torch.uint8), (0, pw, 0, ph)).bool()
        idx = torch.nn.functional.pad(torch.arange(h * w).reshape(h, w) + index_offset, (0, pw, 0, ph), value=-1)
        th, tw = (h + ph) // tile, (w + pw) // tile

        def tiles(x: torch.Tensor) -> torch.Tensor:
            x = x.reshape(th, tile, tw, tile, *x.shape[2:]).transpose(1, 2)
            return x.reshape(th * tw, tile * tile, *x.shape[4:])

        d, v, idx = tiles(d), tiles(v), tiles(idx)
        keep = v.any(1)
        d, v, idx = d[keep], v[keep], idx[keep]
        idx = torch.where(v, idx, torch.full_like(idx, -1))
        vr = v[:, :, None, None].expand_as(d)  # [T, P, K, 3]
        d = torch.where(vr, d, torch.zeros_like(d))
        axis = d.sum((1, 2))
        norm = torch.linalg.vector_norm(axis, dim=-1, keepdim=True)
        axis = torch.where(norm > 1e-9, axis / norm.clamp_min(1e-12), torch.tensor([0.0, 0.0, 1.0], dtype=d.dtype))
        d = torch.where(vr, d, axis[:, None, None, :].expand_as(d))
        cos = (d * axis[:, None, None, :]).sum(-1).clamp(-1.0, 1.0)
        half = torch.acos(cos.amin((1, 2))) + 1e-4
        half = torch.where(norm[:, 0] > 1e-9, half, torch.full_like(half, math.pi))
        t = d.shape[0]
        dirs_cm = d.reshape(t, -1, 3).transpose(1, 2).to(dtype).contiguous()
        return cls(
            origins=origin.to(dtype).reshape(1, 3).expand(t, 3).contiguous(),
            dirs=dirs_cm,
            inv_dirs=1.0 / dirs_cm,
            axis=axis.to(dtype),
            half_angle=half.to(dtype),
            pixel_index=idx,
        )

    @classmethod
    def from_rays(cls, origins: torch.Tensor, dirs: torch.Tensor) -> "RayTiles":
        """Arbitrary rays: one ray per tile (exact per-ray origin and a tight cone).

        Args:
            origins: [N, 3] origins (m); dirs: [N, 3] directions (normalised here).
        """
        n = dirs.shape[0]
        dirs = dirs / torch.linalg.vector_norm(dirs, dim=-1, keepdim=True)
        cm = dirs[:, :, None].contiguous()
        return cls(origins.clone(), cm, 1.0 / cm, dirs.clone(), torch.full((n,), 1e-4, dtype=dirs.dtype),
                   torch.arange(n)[:, None])

    def cat(self, other: "RayTiles") -> "RayTiles":
        names = ("origins", "dirs", "inv_dirs", "axis", "half_angle", "pixel_index")
        return RayTiles(*(torch.cat((getattr(self, f), getattr(other, f))) for f in names))


def _is_identity(rot: tuple[float, ...]) -> bool:
    return all(abs(a - b) < 1e-15 for a, b in zip(rot, (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)))


#: A culling sphere may subtend at most ~2 asin(0.5) = 60 deg from the rig centre; bigger ones are split.
_CULL_RATIO = 0.5
#: At most this many culling spheres per primitive.
_MAX_CULL_PIECES = 64


def culling_spheres(prim: Primitive) -> list[tuple[np.ndarray, float]]:
    """Spheres (centre, radius) whose union covers a bounded primitive, for cone culling; [] if unbounded.

    One bounding sphere is a poor cull for a long or large box near the rig (a sidewalk, a building: the sphere
    may even contain the rig, so every tile becomes a candidate). Such primitives are covered instead by the
    bounding spheres of sub-boxes, halving the longest axis until each sphere is small against its distance.
    """
    bound = prim.bounds()
    if bound is None:
        return []
    if isinstance(prim, Sphere):
        return [(np.asarray(bound[0], dtype=np.float64), float(bound[1]))]
    if isinstance(prim, Box):
        half = np.asarray(prim.half_extents, dtype=np.float64)
    elif isinstance(prim, Cylinder):
        half = np.array([prim.radius, prim.half_height, prim.radius], dtype=np.float64)
    else:
        assert isinstance(prim, Ellipsoid)
        half = np.asarray(prim.radii, dtype=np.float64)
    rot = np.asarray(prim.rotation, dtype=np.float64).reshape(3, 3)
    todo = [(np.asarray(prim.center, dtype=np.float64), half)]
    done: list[tuple[np.ndarray, float]] = []
    while todo:
        center, h = todo.pop()
        radius = float(np.linalg.norm(h))
        if radius <= _CULL_RATIO * float(np.linalg.norm(center)) or len(done) + len(todo) >= _MAX_CULL_PIECES - 1:
            done.append((center, radius))
            continue
        axis = int(np.argmax(h))
        h2 = h.copy()
        h2[axis] /= 2.0
        shift = rot[:, axis] * h2[axis]
        todo.extend([(center - shift, h2), (center + shift, h2)])
    return done


#: Normal formula per primitive type (see :func:`surface_normals`).
_NORMAL_KIND = {Sphere: 0, EnclosingSphere: 1, Plane: 2, Box: 3, Cylinder: 4, Ellipsoid: 5}


class _Compiled:
    """One primitive prepared for tracing: culling bounds, a closed-form intersection kernel, normal parameters.

    Kernels take tile origins ``o`` [n, 3] and component-major directions ``d`` [n, 3, S] and return the nearest hit
    distance ``t`` [n, S] (inf on a miss). They are written for few tensor operations per call (each costs a few
    microseconds of dispatch, which dominates at these sizes): whole [n, 3, S] blocks at once, in-place updates,
    ``masked_fill_`` instead of ``where`` with scalars. A NaN from a degenerate case (a ray exactly parallel to a
    slab and exactly on its plane) fails the final ``t_in <= t_out`` test and counts as a miss.

    Attributes:
        pid: the primitive's index in the scene (its hit id and material id).
        prim: the primitive.
        rank: its lower-bound distance from the rig centre (m); the trace goes nearest first.
    """

    def __init__(self, pid: int, prim: Primitive, dtype: torch.dtype,
                 cull: list[tuple[np.ndarray, float]] | None = None) -> None:
        self.pid, self.prim, self.dtype = pid, prim, dtype
        self.rank = prim.distance()
        self.bound = prim.bounds()
        self.cull = culling_spheres(prim) if cull is None else cull
        center = getattr(prim, "center", None) or (0.0, 0.0, 0.0)
        rotation = getattr(prim, "rotation", None)
        self.rotated = rotation is not None and not _is_identity(rotation)
        rot = rotation if rotation is not None else (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
        # Every tensor parameter in one allocation (one torch.tensor call per primitive; the rest are views):
        # centre 3 | rotation 9 | slab_lo 3 | slab_hi 3 | inverse radii 3 | plane normal 3.
        if isinstance(prim, Box):
            h = prim.half_extents
            lo = [-h[j] for j in range(3)] if self.rotated else [center[j] - h[j] for j in range(3)]
            hi = [h[j] for j in range(3)] if self.rotated else [center[j] + h[j] for j in range(3)]
        else:
            lo = hi = [0.0, 0.0, 0.0]
        inv_radii = [1.0 / r for r in prim.radii] if isinstance(prim, Ellipsoid) else [1.0, 1.0, 1.0]
        normal = list(prim.normal) if isinstance(prim, Plane) else [0.0, 0.0, 0.0]
        params = torch.tensor([*center, *rot, *lo, *hi, *inv_radii, *normal], dtype=dtype)
        self.center = params[0:3]
        self.rot = params[3:12].view(3, 3)
        # Rows of R as [1, 3, 1]: local directions R^T d = sum_i d_i R[i, :] over whole [n, 3, S] blocks.
        self.rot_rows = [self.rot[i].view(1, 3, 1) for i in range(3)] if self.rotated else []
        self.slab_lo, self.slab_hi = params[12:15], params[15:18]  # local frame if rotated, else the rig frame
        self.inv_radii = params[18:21]
        # Axis-aligned boxes reuse the tiles' precomputed 1/d.
        self.needs_inverse = isinstance(prim, Box) and not self.rotated
        if isinstance(prim, Plane):
            self.normal = params[21:24]
            self.offset = float(np.dot(prim.point, prim.normal))
            nz = [j for j in range(3) if prim.normal[j] != 0.0]
            self.plane_axis = nz[0] if len(nz) == 1 else None

    def lower_bound(self, origins: torch.Tensor) -> torch.Tensor:
        """[T] a lower bound of the hit distance of an unbounded primitive from each origin [T, 3] (bounded ones:
        :func:`_bounded_culling`)."""
        p = self.prim
        if isinstance(p, Plane):
            return (origins * self.normal).sum(-1) - self.offset
        assert isinstance(p, EnclosingSphere)
        return p.radius - torch.linalg.vector_norm(origins - self.center, dim=-1)

    def candidates(self, tiles: RayTiles) -> torch.Tensor:
        """[T] bool: tiles whose cone may meet an unbounded primitive (bounded ones: :func:`_bounded_culling`)."""
        if isinstance(self.prim, Plane):
            # One-sided: only tiles in front of the plane whose cone reaches towards it.
            front = self.lower_bound(tiles.origins) > 0
            cos = -(tiles.axis * self.normal).sum(-1)
            return front & (torch.acos(cos.clamp(-1.0, 1.0)) < tiles.half_angle + math.pi / 2)
        return torch.ones(tiles.origins.shape[0], dtype=torch.bool)

    def _local(self, o: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Origins [n, 3] and directions [n, 3, S] in the primitive's local frame (``R^T (x - c)``, ``R^T d``)."""
        ol = ((o - self.center)[:, :, None] * self.rot).sum(1)
        if not self.rotated:
            return ol, d
        r0, r1, r2 = self.rot_rows
        dl = d[:, 0:1] * r0
        dl.addcmul_(d[:, 1:2], r1).addcmul_(d[:, 2:3], r2)
        return ol, dl

    def intersect(self, o: torch.Tensor, d: torch.Tensor, inv_d: torch.Tensor | None) -> torch.Tensor:
        p = self.prim
        if isinstance(p, Sphere):
            return self._sphere(o, d, p.radius, inside=False)
        if isinstance(p, EnclosingSphere):
            return self._sphere(o, d, p.radius, inside=True)
        if isinstance(p, Plane):
            return self._plane(o, d)
        if isinstance(p, Box):
            return self._box(o, d, inv_d)
        if isinstance(p, Cylinder):
            return self._cylinder(o, d, p.radius, p.half_height)
        assert isinstance(p, Ellipsoid)
        return self._ellipsoid(o, d)

    def _sphere(self, o: torch.Tensor, d: torch.Tensor, r: float, inside: bool) -> torch.Tensor:
        oc = o - self.center  # [n, 3]
        b = (d * oc[:, :, None]).sum(1)  # [n, S]
        c = (oc * oc).sum(-1, keepdim=True).sub_(r * r)  # [n, 1]
        disc = torch.addcmul(c.neg_(), b, b)  # b^2 - c
        miss = disc < 0
        root = disc.clamp_min_(0.0).sqrt_()
        # Outside: the near root -b - sqrt; inside (an enclosure): the far root -b + sqrt.
        t = root.sub_(b) if inside else root.add_(b).neg_()
        return t.masked_fill_(miss.logical_or_(t <= _T_EPS), _INF)

    def _plane(self, o: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        if self.plane_axis is not None:
            denom = d[:, self.plane_axis] * float(self.normal[self.plane_axis])
        else:
            denom = (d * self.normal[None, :, None]).sum(1)
        height = (o * self.normal).sum(-1, keepdim=True).sub_(self.offset)  # [n, 1] origin above the plane
        t = height.neg_() / denom
        ok = (denom < -1e-12).logical_and_(t > _T_EPS)
        return t.masked_fill_(ok.logical_not_(), _INF)

    def _box(self, o: torch.Tensor, d: torch.Tensor, inv_d: torch.Tensor | None) -> torch.Tensor:
        if inv_d is None:  # rotated box: slabs in the local frame
            o, d = self._local(o, d)
            inv_d = d.reciprocal()
        t1 = (self.slab_lo - o)[:, :, None] * inv_d  # [n, 3, S], all three slabs at once
        t2 = (self.slab_hi - o)[:, :, None] * inv_d
        t_in = torch.minimum(t1, t2).amax(1)
        t_out = torch.maximum(t1, t2).amin(1)
        ok = (t_in <= t_out).logical_and_(t_in > _T_EPS)
        return t_in.masked_fill_(ok.logical_not_(), _INF)

    def _cylinder(self, o: torch.Tensor, d: torch.Tensor, r: float, hh: float) -> torch.Tensor:
        ol, dl = self._local(o, d)
        dx, dy, dz = dl.unbind(1)
        ox, oy, oz = ol[:, :, None].unbind(1)  # [n, 1] each
        a = dx * dx
        a.addcmul_(dz, dz)
        b = dx * ox
        b.addcmul_(dz, oz)
        c = (ox * ox).add_(oz * oz).sub_(r * r)  # [n, 1]
        disc = b * b
        disc.addcmul_(a, c, value=-1.0)
        radial_ok = disc >= 0
        root = disc.clamp_min_(0.0).sqrt_()
        inv_a = a.reciprocal_()
        # Rays parallel to the axis (a = 0) give NaN here and count as misses (measure zero).
        tr_in = (b + root).mul_(inv_a).neg_()
        tr_out = root.sub_(b).mul_(inv_a)
        inv_y = dy.reciprocal()
        t1 = (-hh - oy) * inv_y
        t2 = (hh - oy) * inv_y
        t_in = torch.maximum(torch.minimum(t1, t2), tr_in)
        t_out = torch.maximum(t1, t2)
        torch.minimum(t_out, tr_out, out=t_out)
        ok = (t_in <= t_out).logical_and_(t_in > _T_EPS).logical_and_(radial_ok)
        return t_in.masked_fill_(ok.logical_not_(), _INF)

    def _ellipsoid(self, o: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        ol, dl = self._local(o, d)
        ds = dl * self.inv_radii[None, :, None]  # unit-sphere space
        os_ = ol * self.inv_radii  # [n, 3]
        a = (ds * ds).sum(1)
        b = (ds * os_[:, :, None]).sum(1)
        c = (os_ * os_).sum(-1, keepdim=True).sub_(1.0)  # [n, 1]
        disc = b * b
        disc.addcmul_(a, c, value=-1.0)
        miss = disc < 0
        t = disc.clamp_min_(0.0).sqrt_().add_(b).neg_().div_(a)
        return t.masked_fill_(miss.logical_or_(t <= _T_EPS), _INF)

    def normal_params(self) -> list[float]:
        """The row of :func:`surface_normals`' parameter table: kind, centre (3), rotation (9), size (3)."""
        p = self.prim
        kind = _NORMAL_KIND[type(p)]
        center = list(getattr(p, "center", (0.0, 0.0, 0.0)))
        rot = list(getattr(p, "rotation", (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)))
        if isinstance(p, Plane):
            size = list(p.normal)  # planes: the constant normal
        elif isinstance(p, Box):
            size = list(p.half_extents)
        elif isinstance(p, Cylinder):
            size = [p.radius, p.half_height, p.radius]
        elif isinstance(p, Ellipsoid):
            size = list(p.radii)
        else:
            size = [1.0, 1.0, 1.0]
        return [float(kind), *map(float, center), *map(float, rot), *map(float, size)]


@dataclass(frozen=True)
class Hits:
    """Nearest hits of tiled rays: ``t`` [T, S] (m, inf = none), ``ids`` [T, S] int32 (-1 = none)."""

    t: torch.Tensor
    ids: torch.Tensor


def compile_scene(scene: Scene, dtype: torch.dtype, culls: list | None = None) -> list[_Compiled]:
    """The scene's primitives prepared for tracing, in scene order (index = primitive id).

    Args:
        culls: the primitives' :func:`culling_spheres`, if already computed (they do not depend on ``dtype``).
    """
    if culls is None:
        culls = [culling_spheres(p) for p in scene.primitives]
    return [_Compiled(i, p, dtype, c) for i, (p, c) in enumerate(zip(scene.primitives, culls))]


def _bounded_culling(prims: list[_Compiled], tiles: RayTiles) -> tuple[torch.Tensor, torch.Tensor]:
    """Cone-vs-sphere tests of every bounded primitive's culling spheres against every tile, vectorised.

    Returns:
        candidates: [B, T] bool, the tile's cone meets one of the primitive's culling spheres.
        lower: [B, T] lower bound (m) of the hit distance from the tile origin (nearest culling sphere).
    """
    dtype = tiles.dirs.dtype
    pieces = [piece for p in prims for piece in p.cull]
    centers = torch.tensor(np.stack([c for c, _ in pieces]), dtype=dtype)  # [Q, 3]
    radii = torch.tensor([r for _, r in pieces], dtype=dtype)[:, None]  # [Q, 1]
    v = centers[:, None, :] - tiles.origins[None]  # [Q, T, 3]
    dist = torch.linalg.vector_norm(v, dim=-1)
    cos = (v * tiles.axis[None]).sum(-1) / dist.clamp_min(1e-12)
    gamma = torch.acos(cos.clamp_(-1.0, 1.0))
    beta = torch.asin((radii / dist.clamp_min(1e-12)).clamp_(max=1.0))
    cand = (dist <= radii) | (gamma <= tiles.half_angle[None] + beta)
    lower = dist - radii
    if len(pieces) == len(prims):
        return cand, lower
    counts = torch.tensor([len(p.cull) for p in prims])
    seg = torch.repeat_interleave(torch.arange(len(prims)), counts)  # piece -> primitive
    hits = torch.zeros((len(prims), cand.shape[1]), dtype=torch.int32).index_add_(0, seg, cand.to(torch.int32))
    cand_p = hits > 0
    lower_p = torch.full((len(prims), lower.shape[1]), _INF, dtype=dtype).scatter_reduce_(
        0, seg[:, None].expand_as(lower), lower, reduce="amin")
    return cand_p, lower_p


def trace(prims: list[_Compiled], tiles: RayTiles) -> Hits:
    """Per-ray nearest hit over all primitives."""
    n_tiles, _, s = tiles.dirs.shape
    dtype = tiles.dirs.dtype
    t_best = torch.full((n_tiles, s), _INF, dtype=dtype)
    ids = torch.full((n_tiles, s), -1, dtype=torch.int32)  # int32: half the gather/scatter traffic of int64
    tile_far = torch.full((n_tiles,), _INF, dtype=dtype)  # farthest current hit of each tile
    # Nearest bounded primitives first: their hits let farther primitives skip whole tiles; then the unbounded.
    bounded = sorted((p for p in prims if p.bound is not None), key=lambda c: (c.rank, c.pid))
    unbounded = sorted((p for p in prims if p.bound is None), key=lambda c: (c.rank, c.pid))
    cand_b, lower_b = _bounded_culling(bounded, tiles) if bounded else (None, None)
    for k, prim in enumerate(bounded + unbounded):
        if k < len(bounded):
            cand = cand_b[k] & (tile_far > lower_b[k])  # type: ignore[index]
        else:
            cand = prim.candidates(tiles) & (tile_far > prim.lower_bound(tiles.origins))
        idx = cand.nonzero().squeeze(1)
        if idx.numel() == 0:
            continue
        if idx.numel() == n_tiles:  # e.g. a background: no gather/scatter copies needed
            t = prim.intersect(tiles.origins, tiles.dirs, tiles.inv_dirs if prim.needs_inverse else None)
            better = t < t_best
            torch.minimum(t, t_best, out=t_best)
            ids.masked_fill_(better, prim.pid)
            tile_far = t_best.amax(1)
            continue
        # index_select / index_copy_: several times faster on CPU than advanced indexing, same result.
        inv = tiles.inv_dirs.index_select(0, idx) if prim.needs_inverse else None
        t = prim.intersect(tiles.origins.index_select(0, idx), tiles.dirs.index_select(0, idx), inv)
        tb = t_best.index_select(0, idx)
        better = t < tb
        if not bool(better.any()):
            continue
        torch.minimum(t, tb, out=tb)
        t_best.index_copy_(0, idx, tb)
        ids.index_copy_(0, idx, ids.index_select(0, idx).masked_fill_(better, prim.pid))
        tile_far.index_copy_(0, idx, tb.amax(1))
    return Hits(t_best, ids)


def surface_normals(prims: list[_Compiled], points: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
    """[N, 3] unit normals at surface points [N, 3] of the primitives ``ids`` [N] (zeros where ``ids < 0``).

    Normals face out of solids and towards the rig for planes and enclosures. They are computed from the point (not
    carried through the trace), one primitive type at a time: each sample gathers its primitive's parameters, so the
    cost does not grow with the number of primitives.
    """
    dtype = points.dtype
    out = torch.zeros_like(points)
    if ids.numel() == 0:
        return out
    table = torch.tensor([c.normal_params() for c in prims] + [[-1.0] + [0.0] * 15], dtype=dtype)
    kinds = table[:, 0].to(torch.long)
    sample_kind = kinds.index_select(0, torch.where(ids < 0, len(prims), ids))
    for kind in sorted(set(kinds[:-1].tolist())):
        sel = (sample_kind == kind).nonzero().squeeze(1)
        if sel.numel() == 0:
            continue
        prim_ids = ids.index_select(0, sel)
        if kind == _NORMAL_KIND[Plane]:  # constant normals: no point needed
            out.index_copy_(0, sel, table[:, 13:16].index_select(0, prim_ids))
            continue
        out.index_copy_(0, sel, _normals_of_kind(kind, points.index_select(0, sel), table.index_select(0, prim_ids)))
    return out


def _normals_of_kind(kind: int, points: torch.Tensor, par: torch.Tensor) -> torch.Tensor:
    """Normals [n, 3] at points [n, 3] of primitives of one type, with their parameter rows ``par`` [n, 16]."""
    rel = points - par[:, 1:4]
    if kind in (_NORMAL_KIND[Sphere], _NORMAL_KIND[EnclosingSphere]):
        return _normalise(rel if kind == _NORMAL_KIND[Sphere] else rel.neg_())
    r = par[:, 4:13]  # row-major rotation: r[:, 3 * i + j] = R[i, j]
    size = par[:, 13:16]
    x, y, z = rel[:, 0], rel[:, 1], rel[:, 2]
    lx, ly, lz = (x * r[:, j] + y * r[:, 3 + j] + z * r[:, 6 + j] for j in range(3))  # R^T rel
    if kind == _NORMAL_KIND[Box]:
        # The face whose slab coordinate is largest relative to its half extent.
        r0, r1, r2 = lx.abs() / size[:, 0], ly.abs() / size[:, 1], lz.abs() / size[:, 2]
        a0 = (r0 >= r1) & (r0 >= r2)
        a1 = ~a0 & (r1 >= r2)
        a2 = ~a0 & ~a1
        nx, ny, nz = torch.sign(lx) * a0, torch.sign(ly) * a1, torch.sign(lz) * a2
    elif kind == _NORMAL_KIND[Cylinder]:
        # A cap where the axial coordinate is relatively farther out than the radial one.
        rho = torch.sqrt(lx * lx + lz * lz)
        cap = (ly.abs() / size[:, 1]) > (rho / size[:, 0])
        nx, ny, nz = torch.where(cap, 0.0, lx), torch.where(cap, torch.sign(ly), 0.0), torch.where(cap, 0.0, lz)
    else:  # ellipsoid: the gradient of sum (x_j / s_j)^2
        nx, ny, nz = lx / size[:, 0] ** 2, ly / size[:, 1] ** 2, lz / size[:, 2] ** 2
    world = torch.stack([nx * r[:, 3 * i] + ny * r[:, 3 * i + 1] + nz * r[:, 3 * i + 2] for i in range(3)], dim=-1)
    return _normalise(world)


_F = TypeVar("_F", bound=Callable)


def single_threaded(fn: _F) -> _F:
    """Run ``fn`` with one torch intra-op thread, restoring the caller's setting afterwards.

    The renderer's tensors (10^4..10^6 elements, thousands of small ops per frame) gain little from intra-op
    threads, and where the cores are shared OpenMP's spinning threads make it several times slower; parallelism
    comes from worker processes instead (``generate_dataset(workers=...)``). Results do not depend on it.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        threads = torch.get_num_threads()
        if threads == 1:
            return fn(*args, **kwargs)
        torch.set_num_threads(1)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.set_num_threads(threads)

    return wrapper  # type: ignore[return-value]


@dataclass(frozen=True)
class RenderedFrame:
    """One rendered frame.

    Attributes:
        images: [4, H, W, 3] uint8 RGB fisheye images (black outside the FoV).
        invdepth: [W_gt / 2, W_gt] float32 ground-truth inverse depth (1/m, 0 = infinity), full sphere.
    """

    images: np.ndarray
    invdepth: np.ndarray


class RigRenderer:
    """Renders scenes through one rig; the per-pixel rays are computed once and reused for every frame.

    Args:
        rig: the calibrated rig (images are rendered at its ``image_size``).
        gt_width: width W of the ground-truth panorama (W/2 rows, latitude -90..90 deg).
        supersample: subsamples per pixel edge (see :func:`subsample_offsets`).
        tile: tile edge in pixels.
    """

    @single_threaded
    def __init__(self, rig: Rig, gt_width: int, supersample: int = 2, tile: int = 8) -> None:
        if gt_width < 4 or gt_width % 2:
            raise ValueError(f"gt_width must be an even number >= 4, got {gt_width}")
        self.rig = rig
        self.gt_width = gt_width
        self.supersample = supersample
        self.bank = WaveBank.create(torch.float32)
        self.pixel_angle = _pixel_angle(rig.cameras[0])
        offsets = subsample_offsets(supersample)
        h, w = rig.image_size
        cam_tiles = None
        for i, cam in enumerate(rig.cameras):
            tiles = RayTiles.from_grid(_camera_rays(cam, offsets), cam.fov_mask(), cam.cam2rig.translation, tile,
                                       index_offset=i * h * w)
            cam_tiles = tiles if cam_tiles is None else cam_tiles.cat(tiles)
        assert cam_tiles is not None
        self.cam_tiles = cam_tiles
        k = cam_tiles.samples_per_pixel
        pix = cam_tiles.pixel_index.reshape(-1)
        self._valid_slots = (pix >= 0).nonzero().squeeze(1)  # tile pixel slots that are real FoV pixels
        self._valid_targets = pix.index_select(0, self._valid_slots)  # their flat index in the [4*H*W] images
        per_tile = cam_tiles.pixel_index.shape[1]
        self._pixel_origins = cam_tiles.origins.repeat_interleave(per_tile, dim=0)  # [T*P, 3]
        # Per-pixel sample directions [T*P, K, 3] (the pixel-major view that shading wants).
        self._pixel_dirs = cam_tiles.dirs.transpose(1, 2).reshape(-1, k, 3).contiguous()
        self._pixel_mean_dirs = _normalise(_sum_k(self._pixel_dirs))  # [T*P, 3] for the sky of uniform pixels
        gt_rays = spherical_rays(gt_width // 2, gt_width, 90.0)[:, :, None, :]
        self.gt_tiles = RayTiles.from_grid(gt_rays, torch.ones(gt_rays.shape[:2], dtype=torch.bool),
                                           torch.zeros(3, dtype=torch.float64), tile, dtype=torch.float64)

    def appearance(self, scene: Scene) -> Appearance:
        table = MaterialTable.from_materials([p.material for p in scene.primitives], torch.float32)
        return Appearance(table, scene.lighting, scene.sky, self.pixel_angle, self.bank)

    @single_threaded
    def render(self, scene: Scene) -> RenderedFrame:
        """The four fisheye images and the ground-truth panorama of ``scene``."""
        culls = [culling_spheres(p) for p in scene.primitives]
        return RenderedFrame(self.render_images(scene, culls), self.render_invdepth(scene, culls))

    @single_threaded
    def render_invdepth(self, scene: Scene, culls: list | None = None) -> np.ndarray:
        """[W/2, W] float32 inverse depth (1/m) from the rig centre; 0 where the ray escapes to infinity."""
        hits = trace(compile_scene(scene, torch.float64, culls), self.gt_tiles)
        inv = torch.where(torch.isfinite(hits.t), 1.0 / hits.t, torch.zeros_like(hits.t))
        out = torch.zeros(self.gt_width // 2 * self.gt_width, dtype=torch.float64)
        idx = self.gt_tiles.pixel_index.reshape(-1)
        keep = idx >= 0
        out[idx[keep]] = inv.reshape(-1)[keep]
        return out.reshape(self.gt_width // 2, self.gt_width).to(torch.float32).numpy()

    @single_threaded
    def render_images(self, scene: Scene, culls: list | None = None) -> np.ndarray:
        """[4, H, W, 3] uint8 RGB fisheye images of ``scene``."""
        tiles = self.cam_tiles
        prims = compile_scene(scene, torch.float32, culls)
        hits = trace(prims, tiles)
        look = self.appearance(scene)
        k = tiles.samples_per_pixel
        t = hits.t.reshape(-1, k)  # [T*P, K]
        t = torch.where(torch.isfinite(t), t, torch.zeros_like(t))  # misses: the point is unused, keep it finite
        ids = hits.ids.reshape(-1, k)
        dirs = self._pixel_dirs
        origins = self._pixel_origins
        slots = self._valid_slots
        uniform = (ids == ids[:, :1]).all(1).index_select(0, slots)
        colours = torch.zeros(t.shape[0], 3, dtype=torch.float32)

        # Pixels whose subsamples all see one primitive (or all the sky): one texture lookup at the mean point.
        u = slots[uniform]
        if u.numel():
            mean_hit = _sum_k(dirs * t[..., None]).mul_(1.0 / k).add_(origins)  # [T*P, 3], cheaper than gathering
            pts = mean_hit.index_select(0, u)
            pid = ids[:, 0].index_select(0, u)
            mean_dir = self._pixel_mean_dirs.index_select(0, u)
            colours.index_copy_(0, u, look.shade(pts, surface_normals(prims, pts, pid), mean_dir, pid))
        # Edge pixels: shade every subsample and average (box-filter anti-aliasing).
        m = slots[~uniform]
        if m.numel():
            dm = dirs.index_select(0, m)
            pts = (origins.index_select(0, m)[:, None, :] + dm * t.index_select(0, m)[..., None]).reshape(-1, 3)
            pid = ids.index_select(0, m).reshape(-1)
            c = look.shade(pts, surface_normals(prims, pts, pid), dm.reshape(-1, 3), pid)
            colours.index_copy_(0, m, _sum_k(c.reshape(-1, k, 3)) * (1.0 / k))

        h, w = self.rig.image_size
        out = torch.zeros(len(self.rig.cameras) * h * w, 3, dtype=torch.float32)
        out.index_copy_(0, self._valid_targets, colours.index_select(0, slots))
        img = out.clamp_(0.0, 1.0).mul_(255.0).add_(0.5).to(torch.uint8)
        return img.reshape(len(self.rig.cameras), h, w, 3).numpy()

    @single_threaded
    def trace_rays(self, scene: Scene, origins: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest hits of arbitrary rays (float64), e.g. for visibility checks.

        Args:
            origins: [N, 3] ray origins (m, rig frame).
            dirs: [N, 3] directions (normalised here).

        Returns:
            t: [N] distance (m, inf = none); ids: [N] primitive ids (-1 = none).
        """
        tiles = RayTiles.from_rays(origins.to(torch.float64), dirs.to(torch.float64))
        hits = trace(compile_scene(scene, torch.float64), tiles)
        return hits.t[:, 0], hits.ids[:, 0]


def _sum_k(x: torch.Tensor) -> torch.Tensor:
    """Sum over dim 1 by explicit adds in a fixed order (bit-identical for any thread count)."""
    out = x[:, 0].clone()
    for i in range(1, x.shape[1]):
        out.add_(x[:, i])
    return out


def _normalise(v: torch.Tensor) -> torch.Tensor:
    return v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp_min(1e-12)


def _camera_rays(cam: OcamCamera, offsets: list[tuple[float, float]]) -> torch.Tensor:
    """[H, W, K, 3] float64 unit rays (rig frame) through each pixel's subsample positions.

    The FoV limit is lifted for the subsamples (a rim pixel's outer subsamples lie slightly beyond 110 deg); which
    pixels are rendered is decided by the camera's own ``fov_mask`` at the pixel centre.
    """
    unlimited = replace(cam, max_fov_deg=360.0, _cache={})
    ys, xs = torch.meshgrid(torch.arange(cam.height, dtype=torch.float64),
                            torch.arange(cam.width, dtype=torch.float64), indexing="ij")
    off = torch.tensor(offsets, dtype=torch.float64)  # [K, 2] (dx, dy)
    pix = torch.stack((xs[..., None] + off[:, 0], ys[..., None] + off[:, 1]), dim=-1)  # [H, W, K, 2]
    rays, _ = unlimited.pixel_to_ray(pix)
    rot = cam.cam2rig.rotation
    # rig = R cam, written out per component (no BLAS; see the module docstring).
    out = torch.stack([rays[..., 0] * rot[i, 0] + rays[..., 1] * rot[i, 1] + rays[..., 2] * rot[i, 2]
                       for i in range(3)], dim=-1)
    return out / torch.linalg.vector_norm(out, dim=-1, keepdim=True)


def _pixel_angle(cam: OcamCamera) -> float:
    """Angle (rad) between the rays of two adjacent pixels at the distortion centre."""
    cy, cx = cam.center
    rays, _ = cam.pixel_to_ray(torch.tensor([[cx, cy], [cx + 1.0, cy]], dtype=torch.float64))
    return float(torch.acos((rays[0] * rays[1]).sum().clamp(-1.0, 1.0)))
