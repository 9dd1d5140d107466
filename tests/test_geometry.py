"""OCam model, rig config parsing and spherical sweep grids."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
import yaml

from romnistereo.geometry import (
    OUTSIDE_FOV,
    ConfigError,
    OcamCamera,
    Rig,
    SweepSpec,
    build_sweep_grids,
    invdepths,
    load_or_build_sweep_grids,
    load_rig,
    parse_rig,
    spherical_rays,
)
from romnistereo.geometry import sweep as sweep_module

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "omnimvs_samples"
REAL_CONFIGS = [SHARED / "sunny_single" / "config.yaml", SHARED / "itbt_sample" / "config.yaml"]


def equidistant_camera(cam_id: int, pose: list[float], f: float = 10.0, size: int = 64) -> OcamCamera:
    """A camera whose projection is easy by hand: rho = f * (angle from the optical axis), centre in the middle.

    Only ``inv_poly`` is equidistant (the direct polynomial cannot be), so these tests project with refine=False,
    as the sweep grids do.
    """
    c = (size - 1) / 2.0
    # inv_poly in theta (angle from the image plane, -pi/2 on the axis): rho = f*(theta + pi/2).
    # poly: z(rho) with the ray (x, y, -z); for the round trip only inv_poly matters in these tests.
    return OcamCamera(
        cam_id=cam_id,
        poly=(-f, 0.0, 0.0),
        inv_poly=(f * math.pi / 2, f),
        center=(c, c),
        affine=(1.0, 0.0, 0.0),
        image_size=(size, size),
        max_fov_deg=220.0,
        pose=tuple(float(p) for p in pose),
        invalid_mask_file=f"mask{cam_id}.png",
        img_dir=f"cam{cam_id}",
    )


def toy_rig(min_depth: float = 1.0) -> Rig:
    poses = [
        [0, 0, 0, 0, 0, 0.5],
        [0, math.pi / 2, 0, 0.5, 0, 0],
        [0, math.pi, 0, 0, 0, -0.5],
        [0, -math.pi / 2, 0, -0.5, 0, 0],
    ]
    return Rig(tuple(equidistant_camera(i + 1, p) for i, p in enumerate(poses)), min_depth)


@pytest.mark.parametrize("config", REAL_CONFIGS, ids=lambda p: p.parent.name)
def test_ocam_round_trip_on_real_calibrations(config: Path) -> None:
    if not config.is_file():
        pytest.skip(f"{config} absent: the real calibrations live in ../shared beside the project")
    rig = load_rig(config)
    for cam in rig.cameras:
        step = max(cam.width // 80, 1)
        ys, xs = torch.meshgrid(
            torch.arange(0, cam.height, step, dtype=torch.float64),
            torch.arange(0, cam.width, step, dtype=torch.float64),
            indexing="ij",
        )
        pix = torch.stack((xs, ys), dim=-1) + 0.25  # off the integer lattice on purpose
        rays, valid = cam.pixel_to_ray(pix)
        assert valid.float().mean() > 0.3, "the FoV should cover a good part of the image"
        back, back_valid = cam.ray_to_pixel(rays[valid])
        assert bool(back_valid.all())
        err = (back - pix[valid]).norm(dim=-1)
        assert float(err.max()) < 1e-3, f"cam{cam.cam_id}: round trip error {float(err.max()):.2e} px"


def test_ray_to_pixel_hand_computation() -> None:
    cam = equidistant_camera(1, [0, 0, 0, 0, 0, 0])
    c = (cam.width - 1) / 2.0
    # 30 deg off-axis towards +x (image columns): rho = f * pi/6 to the right of the centre.
    alpha = math.radians(30)
    pix, valid = cam.ray_to_pixel(torch.tensor([[math.sin(alpha), 0.0, math.cos(alpha)]], dtype=torch.float64), refine=False)
    assert bool(valid[0])
    assert torch.allclose(pix[0], torch.tensor([c + 10 * alpha, c], dtype=torch.float64), atol=1e-9)
    # 100 deg off-axis towards +y (rows): still inside the 110 deg half-FoV.
    alpha = math.radians(100)
    pix, valid = cam.ray_to_pixel(torch.tensor([[0.0, math.sin(alpha), math.cos(alpha)]], dtype=torch.float64), refine=False)
    assert bool(valid[0])
    assert torch.allclose(pix[0], torch.tensor([c, c + 10 * alpha], dtype=torch.float64), atol=1e-9)
    # 115 deg: outside.
    alpha = math.radians(115)
    pix, valid = cam.ray_to_pixel(torch.tensor([[0.0, math.sin(alpha), math.cos(alpha)]], dtype=torch.float64), refine=False)
    assert not bool(valid[0]) and bool(torch.isnan(pix).all())


def test_spherical_rays_layout() -> None:
    rays = spherical_rays(5, 8, phi_deg=45.0)
    assert rays.shape == (5, 8, 3)
    assert torch.allclose(rays.norm(dim=-1), torch.ones(5, 8, dtype=torch.float64))
    # Middle row, column W/2 looks forward (+z), 3W/4 right (+x), W/4 left (-x), 0 back (-z).
    assert torch.allclose(rays[2, 4], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(rays[2, 6], torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(rays[2, 2], torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(rays[2, 0], torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64), atol=1e-12)
    # Top row is 45 deg up (-y), bottom row 45 deg down.
    assert math.isclose(float(rays[0, 4, 1]), -math.sin(math.pi / 4), abs_tol=1e-12)
    assert math.isclose(float(rays[4, 4, 1]), math.sin(math.pi / 4), abs_tol=1e-12)


def test_grid_values_against_hand_computation() -> None:
    rig = toy_rig(min_depth=1.0)
    spec = SweepSpec(equirect_size=(8, 16), num_invdepth=8, phi_deg=45.0, num_downsample=1)
    grids = build_sweep_grids(rig, spec)
    assert grids.shape == (4, 4, 8, 4, 2) and grids.dtype == torch.float32
    inv = invdepths(8, 1.0)
    rays = spherical_rays(4, 8, 45.0)
    size, f = 64, 10.0
    c = (size - 1) / 2.0
    for (i, j, n) in [(1, 4, 3), (2, 5, 2), (0, 3, 1), (3, 0, 3)]:
        depth = 1.0 / float(inv[2 * n])  # every other inverse depth
        point = rays[i, j] * depth
        for k, cam in enumerate(rig.cameras):
            # Camera k looks along its rotated +z; bring the point into its frame by hand.
            yaw = [0.0, math.pi / 2, math.pi, -math.pi / 2][k]
            centre = torch.tensor([math.sin(yaw), 0.0, math.cos(yaw)], dtype=torch.float64) * 0.5
            rel = point - centre
            x_axis = torch.tensor([math.cos(yaw), 0.0, -math.sin(yaw)], dtype=torch.float64)
            z_axis = torch.tensor([math.sin(yaw), 0.0, math.cos(yaw)], dtype=torch.float64)
            px, py, pz = float(rel @ x_axis), float(rel[1]), float(rel @ z_axis)
            alpha = math.atan2(math.hypot(px, py), pz)
            if alpha > math.radians(110):
                expected = [OUTSIDE_FOV, OUTSIDE_FOV]
            else:
                r = math.hypot(px, py)
                col = c + f * alpha * px / r
                row = c + f * alpha * py / r
                expected = [min(max(col / (size - 1) * 2 - 1, -2.0), 1.0), min(max(row / (size - 1) * 2 - 1, -2.0), 1.0)]
            got = grids[k, i, j, n].tolist()
            assert got == pytest.approx(expected, abs=1e-5), (k, i, j, n)


def test_outside_fov_sentinel_exactly_where_camera_cannot_see() -> None:
    rig = toy_rig(min_depth=1.0)
    spec = SweepSpec(equirect_size=(16, 64), num_invdepth=16, phi_deg=45.0)
    grids = build_sweep_grids(rig, spec)
    _, h, w, n, _ = spec.grid_shape
    rays = spherical_rays(h, w, 45.0)
    depths = 1.0 / invdepths(16, 1.0)[::2]
    points = rays[:, :, None, :] * depths[:, None]
    for k, cam in enumerate(rig.cameras):
        rel = points - cam.cam2rig.translation
        axis = cam.cam2rig.rotation[:, 2]
        cosang = (rel @ axis) / rel.norm(dim=-1)
        outside = cosang < math.cos(math.radians(110))
        sentinel = (grids[k] == OUTSIDE_FOV).all(dim=-1)
        assert torch.equal(sentinel, outside), f"camera {k + 1}"
        assert bool(outside.any()) and bool((~outside).any())


def test_grid_cache_reuses_and_invalidates(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    spec = SweepSpec(equirect_size=(8, 16), num_invdepth=8)
    rig = toy_rig()
    first = load_or_build_sweep_grids(rig, spec, tmp_path)
    files = list((tmp_path / "sweep_grids").glob("*.npy"))
    assert len(files) == 1

    def fail(*_: object) -> None:
        raise AssertionError("cache not used")

    monkeypatch.setattr(sweep_module, "build_sweep_grids", fail)
    assert torch.equal(load_or_build_sweep_grids(rig, spec, tmp_path), first)
    monkeypatch.undo()

    cams = list(rig.cameras)
    cams[2] = OcamCamera(**{**cams[2].__dict__, "inv_poly": (10 * math.pi / 2, 11.0), "_cache": {}})
    changed = Rig(tuple(cams), rig.min_depth)
    second = load_or_build_sweep_grids(changed, spec, tmp_path)
    assert len(list((tmp_path / "sweep_grids").glob("*.npy"))) == 2
    assert torch.equal(second, build_sweep_grids(changed, spec))
    assert not torch.equal(second[2], first[2])
    # Another min depth is another sweep too.
    third = load_or_build_sweep_grids(toy_rig(min_depth=2.0), spec, tmp_path)
    assert not torch.equal(third, first)


def test_corrupt_cache_file_is_rebuilt(tmp_path: Path) -> None:
    spec = SweepSpec(equirect_size=(8, 16), num_invdepth=8)
    rig = toy_rig()
    good = load_or_build_sweep_grids(rig, spec, tmp_path)
    (path,) = (tmp_path / "sweep_grids").glob("*.npy")
    path.write_bytes(b"garbage")
    with pytest.warns(UserWarning, match="rebuilding"):
        again = load_or_build_sweep_grids(rig, spec, tmp_path)
    assert torch.equal(again, good)


def _sample_config() -> dict:
    return toy_rig().to_config() | {"dataset": {"img_fmt": "cam%d/%05d.png", "start": 1, "step": 1, "end": 3}}


def test_config_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(_sample_config()))
    rig = load_rig(tmp_path)
    assert rig.cameras == toy_rig().cameras
    assert rig.dataset["img_fmt"] == "cam%d/%05d.png"
    assert rig.fingerprint() == toy_rig().fingerprint()


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d["cameras"][1].pop("inv_poly"), r"cameras\[1\]\.inv_poly"),
        (lambda d: d["cameras"][0].__setitem__("pose", [0, 0, 0, 0, 0.6]), r"cameras\[0\]\.pose.*6 numbers"),
        (lambda d: d["config"].pop("omnimvs_sweep_min_depth"), r"config\.omnimvs_sweep_min_depth"),
        (lambda d: d["cameras"].pop(), r"'cameras' must list 4"),
        (lambda d: d["dataset"].__setitem__("img_fmt", "cam.png"), r"dataset\.img_fmt"),
        (lambda d: d["cameras"][3].__setitem__("center", "middle"), r"cameras\[3\]\.center"),
    ],
    ids=["no-inv_poly", "short-pose", "no-min-depth", "three-cameras", "bad-img_fmt", "mistyped-center"],
)
def test_bad_config_names_file_and_key(tmp_path: Path, mutate, message: str) -> None:  # noqa: ANN001
    doc = _sample_config()
    mutate(doc)
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match=message) as err:
        load_rig(path)
    assert str(path) in str(err.value)


def test_missing_config_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        load_rig(tmp_path)
    with pytest.raises(ConfigError, match="expected a mapping"):
        parse_rig([1, 2], tmp_path / "x.yaml")
