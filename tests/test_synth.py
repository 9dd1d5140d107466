"""The synthetic scene generator: exact ray casting, photo-consistency with the GT, presets, anti-aliasing."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from romnistereo.geometry.sweep import spherical_rays
from romnistereo.synth import PRESETS, RigRenderer, load_calibration, make_scene
from romnistereo.synth.render import RayTiles, compile_scene, surface_normals, trace
from romnistereo.synth.scenes import (
    Box,
    Cylinder,
    Ellipsoid,
    EnclosingSphere,
    Plane,
    Scene,
    Sphere,
    _random_rotation,
)
from romnistereo.synth.textures import Lighting, Material, Sky

CAMERA_RADIUS = 0.6  # the urban rig's cameras sit 0.6 m from the centre


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """The tests' own tensor work (brute-force references) is small; OpenMP threads only slow it on shared cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def rig():
    return load_calibration("urban").scaled(0.25)


@pytest.fixture(scope="module")
def renderer(rig):
    return RigRenderer(rig, gt_width=128)


@pytest.fixture(scope="module")
def fast_renderer(rig):
    """One sample per pixel and a small GT: for tests that compare whole images, not edges."""
    return RigRenderer(rig, gt_width=64, supersample=1)


def _flat(rgb: tuple[float, float, float]) -> Material:
    return Material(rgb, rgb, contrast=0.0)


def _sdf(prim, p: np.ndarray) -> np.ndarray:
    """Signed distance (m) of points p [N, 3] to a primitive (independent of the renderer's code)."""
    if isinstance(prim, Sphere):
        return np.linalg.norm(p - prim.center, axis=1) - prim.radius
    if isinstance(prim, EnclosingSphere):
        return prim.radius - np.linalg.norm(p - prim.center, axis=1)
    if isinstance(prim, Plane):
        return (p - prim.point) @ np.asarray(prim.normal)
    rot = np.asarray(prim.rotation).reshape(3, 3)
    local = (p - prim.center) @ rot
    if isinstance(prim, Box):
        q = np.abs(local) - prim.half_extents
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
    if isinstance(prim, Cylinder):
        q = np.stack([np.hypot(local[:, 0], local[:, 2]) - prim.radius, np.abs(local[:, 1]) - prim.half_height], 1)
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
    # ellipsoid: the implicit function's value, zero exactly on the surface
    return np.linalg.norm(local / np.asarray(prim.radii), axis=1) - 1.0


def _single_primitive_scenes() -> list[Scene]:
    rng = np.random.default_rng(3)
    m = _flat((0.5, 0.5, 0.5))
    rot = tuple(_random_rotation(rng).reshape(9))
    tilt = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    prims = [
        Sphere((0.3, -0.2, 3.0), 1.1, m),
        EnclosingSphere((0.4, 0.2, -0.3), 6.0, m),
        Plane((0.0, 1.7, 0.0), (0.0, -1.0, 0.0), m),
        Plane(tuple(float(x) for x in -2.0 * tilt), tuple(float(x) for x in tilt), m),  # 2 m away, oblique
        Box((0.5, 0.3, 3.5), (1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0), (0.8, 0.4, 1.2), m),
        Box((-0.5, 0.3, -3.5), rot, (0.8, 0.4, 1.2), m),
        Cylinder((2.5, 0.0, 0.5), (1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0), 0.5, 1.0, m),
        Cylinder((-2.5, 0.5, 0.5), rot, 0.4, 0.8, m),
        Ellipsoid((0.0, -3.0, 0.0), rot, (1.2, 0.5, 0.8), m),
    ]
    return [Scene((p,), Lighting(), None, 1.0, "test") for p in prims]


def _random_rays(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    o = torch.tensor([0.0, 0.0, CAMERA_RADIUS], dtype=torch.float64).expand(n, 3).clone()
    return o, d / torch.linalg.vector_norm(d, dim=1, keepdim=True)


def test_hits_lie_on_the_surface_and_misses_miss():
    """Every kernel is exact: hit points are on the surface, front-facing, and missed rays never enter the solid."""
    o, d = _random_rays(1500)
    for scene in _single_primitive_scenes():
        prim = scene.primitives[0]
        prims = compile_scene(scene, torch.float64)
        hits = trace(prims, RayTiles.from_rays(o, d))
        t, ids = hits.t[:, 0], hits.ids[:, 0]
        hit = ids >= 0
        assert 20 < int(hit.sum()) <= 1500, type(prim).__name__
        p = (o + t[:, None] * d)[hit]
        assert np.abs(_sdf(prim, p.numpy())).max() < 1e-9, type(prim).__name__
        normals = surface_normals(prims, p, ids[hit])
        assert torch.allclose(torch.linalg.vector_norm(normals, dim=1), torch.ones(len(p), dtype=torch.float64))
        assert bool(((normals * d[hit]).sum(1) < 0).all()), f"{type(prim).__name__}: a normal faces away from its ray"
        if isinstance(prim, (Plane, EnclosingSphere)):
            continue
        # Missed rays: sampled every 2.5 cm up to 10 m, they stay outside the solid (every solid here is > 0.4 m).
        steps = torch.linspace(0.0, 10.0, 401, dtype=torch.float64)
        miss_o, miss_d = o[~hit][:400], d[~hit][:400]
        pts = (miss_o[:, None, :] + steps[None, :, None] * miss_d[:, None, :]).reshape(-1, 3).numpy()
        assert _sdf(prim, pts).min() > -1e-6, f"{type(prim).__name__}: a ray passed through the solid unnoticed"


def test_culled_trace_equals_brute_force(renderer):
    """Tile culling (cones, occlusion, nearest-first) changes nothing: same ids and depths as testing every ray."""
    cases = (("omnithings", renderer.cam_tiles, torch.float32), ("sunny", renderer.cam_tiles, torch.float32),
             ("omnihouse", renderer.gt_tiles, torch.float64), ("sunny", renderer.gt_tiles, torch.float64))
    for preset, tiles, dtype in cases:
        prims = compile_scene(make_scene(preset, 11, 1), dtype)
        hits = trace(prims, tiles)
        t_ref = torch.full_like(hits.t, math.inf)
        id_ref = torch.full_like(hits.ids, -1)
        for prim in prims:
            t = prim.intersect(tiles.origins, tiles.dirs, tiles.inv_dirs if prim.needs_inverse else None)
            id_ref = torch.where(t < t_ref, prim.pid, id_ref)
            t_ref = torch.minimum(t, t_ref)
        assert torch.equal(hits.ids, id_ref), preset
        assert torch.equal(hits.t, t_ref), preset


@pytest.mark.parametrize("preset", list(PRESETS))
def test_presets_keep_min_depth_and_gt_range(preset, renderer):
    """Geometry stays >= min_depth from the rig centre (so cameras are never enclosed) and GT lies in [0, 1/min_depth]."""
    min_depth = PRESETS[preset].min_depth
    assert min_depth >= CAMERA_RADIUS + 0.3
    for frame in range(1, 7):
        scene = make_scene(preset, 5, frame)
        assert all(p.distance() >= min_depth for p in scene.primitives)
        for p in scene.primitives:  # solids keep the rig centre (hence every camera) outside
            if not isinstance(p, (Plane, EnclosingSphere)):
                assert p.distance() > CAMERA_RADIUS
    inv = renderer.render_invdepth(make_scene(preset, 5, 1))
    assert inv.shape == (64, 128) and inv.dtype == np.float32
    assert np.isfinite(inv).all() and inv.min() >= 0.0 and inv.max() <= 1.0 / min_depth
    if preset in ("omnithings", "omnihouse"):
        assert (inv > 0).mean() > 0.999  # enclosed: (nearly) every ray has a finite depth
    else:
        assert 0.05 < (inv == 0).mean() < 0.6  # sky at infinity above the street


def test_street_presets_share_geometry_not_lighting(fast_renderer):
    scenes = [make_scene(p, 21, 3) for p in ("sunny", "cloudy", "sunset")]
    assert scenes[0].primitives == scenes[1].primitives == scenes[2].primitives
    assert len({s.lighting for s in scenes}) == 3
    gts = [fast_renderer.render_invdepth(s) for s in scenes]
    assert np.array_equal(gts[0], gts[1]) and np.array_equal(gts[0], gts[2])
    imgs = [fast_renderer.render_images(s) for s in scenes]
    for a, b in ((0, 1), (0, 2), (1, 2)):
        assert np.abs(imgs[a].astype(int) - imgs[b].astype(int)).mean() > 5
    assert make_scene("sunny", 22, 3).primitives != scenes[0].primitives


def _bilinear(images: torch.Tensor, rig, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Colours [4, M, 3] of rig-frame points [M, 3] sampled bilinearly in each camera, and validity [4, M]."""
    cols, valids = [], []
    for i, cam in enumerate(rig.cameras):
        pix, valid = cam.ray_to_pixel(cam.rig2cam.apply(points))
        h, w = cam.image_size
        valid = valid & (pix[:, 0] > 1) & (pix[:, 0] < w - 2) & (pix[:, 1] > 1) & (pix[:, 1] < h - 2)
        grid = torch.stack((pix[:, 0] / (w - 1) * 2 - 1, pix[:, 1] / (h - 1) * 2 - 1), -1).nan_to_num(0.0).float()
        c = F.grid_sample(images[i].permute(2, 0, 1)[None], grid[None, None], align_corners=True)[0, :, 0].T
        cols.append(c)
        valids.append(valid)
    return torch.stack(cols), torch.stack(valids)


@pytest.mark.parametrize("preset", ["omnithings", "omnihouse", "sunny"])
def test_photo_consistency_at_gt_depth(preset, rig, renderer):
    """GT points seen by two cameras have the same colour in both images; at a wrong depth they do not."""
    scene = make_scene(preset, 7, 1)
    images = torch.from_numpy(renderer.render_images(scene)).float()
    inv = torch.from_numpy(renderer.render_invdepth(scene)).double()
    h, w = inv.shape
    rays = spherical_rays(h, w, 90.0)
    # Away from depth edges: the 3x3 neighbourhood's inverse depth varies by < 3 %.
    pad = F.pad(inv[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    nb = torch.stack([pad[i:i + h, j:j + w] for i in range(3) for j in range(3)])
    ok = (inv > 0) & ((nb.amax(0) - nb.amin(0)) < 0.03 * inv)
    points = (rays / inv[..., None])[ok]
    colours, valid = _bilinear(images, rig, points)
    visible = []
    for cam in rig.cameras:  # occlusion: the camera's own ray must reach the point first
        origin = cam.cam2rig.translation.expand_as(points)
        t, _ = renderer.trace_rays(scene, origin, points - origin)
        dist = torch.linalg.vector_norm(points - origin, dim=1)
        visible.append((t - dist).abs() < 1e-4 * dist)
    seen = torch.stack(visible) & valid
    both = (seen.sum(0) >= 2).nonzero()[:, 0]
    assert both.numel() > 300
    first_two = torch.argsort((~seen[:, both]).to(torch.int8), dim=0, stable=True)[:2]  # two cameras seeing each
    a, b = colours[first_two[0], both], colours[first_two[1], both]
    good = float((a - b).abs().median())
    # Wrong depth: the inverse depth shifted by a quarter of the sweep range (48 of 192 indices).
    wrong_pts = (rays / (inv + 0.25 / scene.min_depth)[..., None])[ok][both]
    wc, wv = _bilinear(images, rig, wrong_pts)
    keep = wv[first_two[0], torch.arange(both.numel())] & wv[first_two[1], torch.arange(both.numel())]
    ar = wc[first_two[0], torch.arange(both.numel())][keep]
    br = wc[first_two[1], torch.arange(both.numel())][keep]
    bad = float((ar - br).abs().median())
    assert keep.sum() > 100
    assert good < 1.5, f"{preset}: colours of one surface point differ between cameras (median {good:.2f})"
    assert bad > 5.0 and bad > 5 * good, f"{preset}: a wrong depth matches too well ({bad:.2f} vs {good:.2f})"


def test_images_black_outside_fov_and_textured_inside(rig, renderer):
    images = renderer.render_images(make_scene("omnithings", 3, 2))
    assert images.shape == (4, 192, 200, 3) and images.dtype == np.uint8
    for img, cam in zip(images, rig.cameras):
        fov = cam.fov_mask().numpy()
        assert not img[~fov].any()
        grey = img.astype(np.float64).mean(-1)
        inner = fov & np.roll(fov, 1, 0) & np.roll(fov, 1, 1)
        grad = np.abs(grey - np.roll(grey, 1, 0)) + np.abs(grey - np.roll(grey, 1, 1))
        # Rich enough to match: most pixels have some local contrast; not flat, not noise.
        assert np.median(grad[inner]) > 2.0
        assert np.median(grad[inner]) < 40.0
        assert grey[fov].std() > 15.0


def test_supersampling_blends_edges(rig):
    """With flat materials and flat light, 1 sample/pixel gives two colours only; 2x2 supersampling blends edges."""
    flat = Lighting(sun_color=(0.0, 0.0, 0.0), ambient_sky=(1.0, 1.0, 1.0), ambient_ground=(1.0, 1.0, 1.0))
    scene = Scene((Sphere((0.0, 0.0, 4.0), 1.5, _flat((0.9, 0.1, 0.1))),
                   EnclosingSphere((0.0, 0.0, 0.0), 20.0, _flat((0.1, 0.1, 0.9)))), flat, Sky(), 1.0, "test")
    fov = rig.cameras[0].fov_mask().numpy()
    point = RigRenderer(rig, 16, supersample=1).render_images(scene)[0][fov]
    smooth = RigRenderer(rig, 16, supersample=2).render_images(scene)[0][fov]
    assert len(np.unique(point, axis=0)) == 2
    mixed = (smooth[:, 0] > 30) & (smooth[:, 0] < 225)
    assert 20 < int(mixed.sum()) < 0.2 * len(smooth)


def test_gt_crop_row_convention():
    """Cropping the full-sphere GT (phi 90, W/2 rows) to the +-45 deg band is the phi-45 panorama up to 1/4 row.

    spherical_rays spaces rows by 2 phi / (h - 1): the full sphere by 180/(W/2 - 1) deg, the +-45 band by
    90/(W/4 - 1) deg. After the official crop (offset round((W/2 - W/4) / 2) = W/8) the band's centre coincides
    and the offset grows linearly to ~0.25 row at its top and bottom rows (0.14 deg at W = 640, 0.35 deg at 256).
    """
    for width in (64, 256, 640):
        full, band = width // 2, width // 4
        offset = int(round((full - band) / 2.0))
        crop = spherical_rays(full, width, 90.0)[offset:offset + band, 0]
        direct = spherical_rays(band, width, 45.0)[:, 0]
        lat_crop = torch.asin(crop[:, 1].clamp(-1, 1))
        lat_direct = torch.asin(direct[:, 1].clamp(-1, 1))
        spacing = math.radians(90.0) / (band - 1)
        err_rows = ((lat_crop - lat_direct) / spacing).abs()
        # Exactly |k - (H - 1)/2| / (2H - 1) rows for row k of the H-row band: 0 in the middle, ~1/4 at the ends.
        k = torch.arange(band, dtype=torch.float64)
        assert torch.allclose(err_rows, (k - (band - 1) / 2).abs() / (2 * band - 1), atol=1e-9)
        assert 0.24 < float(err_rows.max()) <= 0.25


def test_gt_crop_matches_direct_band(rig):
    """The GT rendered over the full sphere and cropped agrees with one rendered directly at +-45 deg."""
    renderer = RigRenderer(rig, gt_width=256)
    scene = make_scene("omnithings", 2, 1)
    full = renderer.render_invdepth(scene)
    band = 64
    offset = int(round((full.shape[0] - band) / 2.0))
    tiles = RayTiles.from_grid(spherical_rays(band, 256, 45.0)[:, :, None, :], torch.ones(band, 256, dtype=torch.bool),
                               torch.zeros(3, dtype=torch.float64), dtype=torch.float64)
    hits = trace(compile_scene(scene, torch.float64), tiles)
    direct = torch.zeros(band * 256, dtype=torch.float64)
    direct[tiles.pixel_index.reshape(-1)] = (1.0 / hits.t).reshape(-1)
    direct = direct.reshape(band, 256).numpy()
    crop = full[offset:offset + band]
    rel = np.abs(crop - direct) / np.maximum(direct, 1e-6)
    assert np.median(rel) < 1e-3
    assert (rel < 0.02).mean() > 0.9  # only pixels on depth edges differ (by the quarter-row shift)
