"""Colour maps, error maps, montages, panorama rendering, point clouds, PLY files and the visualisation callback."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import cv2
import lightning as L
import numpy as np
import pytest
import torch
import yaml
from lightning.pytorch.loggers import TensorBoardLogger

from romnistereo.data.datamodule import OmniMVSDataModule
from romnistereo.formats import read_image, write_image, write_invdepth
from romnistereo.geometry import OcamCamera, Rig, spherical_rays
from romnistereo.training.callbacks import VisualizationCallback
from romnistereo.training.module import RomniStereoModule
from romnistereo.visualize import (
    colorize_invdepth,
    error_map,
    fisheye_montage,
    normalized_to_uint8,
    point_cloud,
    render_panorama,
    write_ply,
)

# A tiny rig (the pattern of tests/test_data_omnimvs.py): 24x32 equidistant 220 deg fisheyes, 0.5 m off centre.
IMG_SIZE = (24, 32)


def equidistant_poly(f: float, max_deg: float = 112.0) -> tuple[float, ...]:
    """The direct polynomial z(rho) of the equidistant lens rho = f * angle, fitted (error < 1e-3 px): the
    rendering projects with both polynomials (inv_poly, refined on poly), so they must describe the same lens."""
    rho = np.linspace(1e-6, f * math.radians(max_deg), 400)
    z = -rho / np.tan(rho / f)
    return tuple(float(c) for c in np.polynomial.polynomial.polyfit(rho, z, 8))


def tiny_camera(cam_id: int, pose: list[float], f: float = 6.0) -> OcamCamera:
    h, w = IMG_SIZE
    return OcamCamera(cam_id=cam_id, poly=equidistant_poly(f), inv_poly=(f * math.pi / 2, f),
                      center=((h - 1) / 2, (w - 1) / 2), affine=(1.0, 0.0, 0.0), image_size=IMG_SIZE,
                      max_fov_deg=220.0, pose=tuple(pose))


def tiny_rig() -> Rig:
    poses = [[0, 0, 0, 0, 0, 0.5], [0, math.pi / 2, 0, 0.5, 0, 0], [0, math.pi, 0, 0, 0, -0.5],
             [0, -math.pi / 2, 0, -0.5, 0, 0]]
    return Rig(tuple(tiny_camera(i + 1, p) for i, p in enumerate(poses)), 0.5, {"img_fmt": "cam%d/%05d.png"})


def hue(rgb: np.ndarray) -> np.ndarray:
    """OpenCV's full-range hue (0..255) of [..., 3] uint8 RGB."""
    return cv2.cvtColor(rgb.reshape(1, -1, 3), cv2.COLOR_RGB2HSV_FULL)[0, :, 0].astype(int)


# ---------------------------------------------------------------------------------------------- colour maps


def test_colorize_invdepth_near_is_warm_and_hue_ordered() -> None:
    ramp = np.linspace(0.0, 2.0, 9, dtype=np.float32)[None].repeat(3, axis=0)  # [3, 9], 1/m
    ramp[2, 0] = np.nan
    rgb = colorize_invdepth(ramp, max_invdepth=2.0)
    assert rgb.shape == (3, 9, 3) and rgb.dtype == np.uint8
    hues = hue(rgb[0, 1:])  # TURBO: blue (far) -> red (near), hue strictly decreasing
    assert np.all(np.diff(hues) < 0), hues
    near, far = rgb[0, -1].astype(int), rgb[0, 1].astype(int)
    assert near[0] > near[2] and far[2] > far[0], (near, far)  # warm near, cold far
    assert np.all(rgb[2, 0] == 0)  # NaN -> black
    # saturation: beyond max_invdepth is the same colour as max_invdepth
    assert np.array_equal(colorize_invdepth(np.array([[5.0]]), 2.0)[0, 0], rgb[0, -1])


def test_error_map_black_where_invalid_and_hotter_for_larger_errors() -> None:
    gt = np.zeros((2, 6), np.float32)
    pred = np.array([[0, 2, 4, 6, 8, 10], [0, 2, 4, 6, 8, 10]], np.float32)
    valid = np.ones((2, 6), bool)
    valid[1] = False
    rgb = error_map(pred, gt, valid, max_error=10)
    assert rgb.shape == (2, 6, 3) and rgb.dtype == np.uint8
    assert np.all(rgb[1] == 0)
    assert np.all(rgb[0].max(axis=1) > 0)  # valid pixels are never black, even at zero error (JET's dark blue)
    assert np.all(np.diff(hue(rgb[0])) < 0)  # JET: blue -> red as the error grows
    nan_pred = pred.copy()
    nan_pred[0, 0] = np.nan
    assert np.all(error_map(nan_pred, gt, np.ones_like(valid))[0, 0] == 0)


def test_fisheye_montage_layout_and_fov_mask() -> None:
    h, w = 4, 5
    colours = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0)]  # front, right, back, left
    raw = np.stack([np.full((h, w, 3), c, np.uint8) for c in colours])
    masks = np.ones((4, h, w), bool)
    masks[:, 0, 0] = False
    out = fisheye_montage(raw, masks)
    assert out.shape == (2 * h, 2 * w, 3) and out.dtype == np.uint8
    assert tuple(out[1, 1]) == colours[0] and tuple(out[1, w + 1]) == colours[1]  # front | right
    assert tuple(out[h + 1, 1]) == colours[3] and tuple(out[h + 1, w + 1]) == colours[2]  # left | back
    assert np.all(out[0, 0] == 0) and np.all(out[h, w] == 0)  # out of FoV
    grey = fisheye_montage(raw[..., 0])
    assert grey.shape == (2 * h, 2 * w, 3) and np.all(grey[1, 1] == 255)


def test_normalized_to_uint8_centres_and_masks() -> None:
    x = torch.zeros(4, 1, 3, 3)
    x[:, 0, 1, 1] = 1.0
    x[:, 0, 0, 1] = -10.0
    rgb, fov = normalized_to_uint8(x)
    assert rgb.shape == (4, 3, 3, 3) and rgb.dtype == np.uint8
    assert fov[0, 1, 1] and not fov[0, 0, 0]
    assert rgb[0, 1, 1, 0] > 128 and rgb[0, 0, 1, 0] == 0


# ---------------------------------------------------------------------------------------------- panorama


def test_render_panorama_constant_colour_everywhere_seen() -> None:
    rig = tiny_rig()
    colour = (10, 200, 30)
    raw = np.broadcast_to(np.array(colour, np.uint8), (4, *IMG_SIZE, 3)).copy()
    inv = np.full((8, 32), 0.2, np.float32)
    inv[0, :4] = 0.0  # "infinitely far": clamped, no inf / NaN
    pano = render_panorama(raw, inv, rig, phi_deg=45.0)
    assert pano.shape == (8, 32, 3) and pano.dtype == np.uint8
    assert np.all(pano == np.array(colour, np.uint8))  # four 220 deg fisheyes see every direction


def test_render_panorama_orientation() -> None:
    """Only the front camera (cam1, +z) is lit: the panorama's centre column sees it, column 0 (-z) does not."""
    rig = tiny_rig()
    raw = np.zeros((4, *IMG_SIZE, 3), np.uint8)
    raw[0] = 240
    pano = render_panorama(raw, np.full((9, 32), 0.1, np.float32), rig, phi_deg=45.0)
    mid = 4
    assert np.all(pano[mid, 16] == 80)  # looking along +z: front (lit), right and left (~90 deg off axis) average
    assert np.all(pano[mid, 10] == 120)  # 67.5 deg towards -x: front and left see it, back and right do not
    assert np.all(pano[mid, 0] == 0)  # looking along -z: the front camera sees nothing


def test_render_panorama_fov_margin() -> None:
    """A camera is sampled only up to max_theta - 0.05 rad from its axis (the official getPanorama).

    At latitude 0 of a 3x360 panorama column j looks 180 - j deg away from +z (1 deg per column); the points are
    1000 km away, so the cameras' 0.5 m offsets do not matter. Front lens: max_theta = 110 deg, margin 2.9 deg.
    """
    rig = tiny_rig()
    raw = np.zeros((4, *IMG_SIZE, 3), np.uint8)
    raw[0] = 200
    pano = render_panorama(raw, np.full((3, 360), 1e-6), rig, phi_deg=45.0)
    assert pano[1, 180 - 105, 0] > 0  # 105 deg: inside the margin
    assert pano[1, 180 - 108, 0] == 0  # 108 deg: inside the FoV but within 0.05 rad of its rim
    assert pano[1, 180 - 112, 0] == 0  # outside the FoV


def test_render_panorama_rejects_wrong_image_size() -> None:
    with pytest.raises(ValueError, match="image_size"):
        render_panorama(np.zeros((4, 10, 10, 3), np.uint8), np.ones((8, 32)), tiny_rig())


# ---------------------------------------------------------------------------------------------- point cloud / PLY


def read_ply(path: Path) -> tuple[list[str], np.ndarray]:
    """Parse a binary little-endian PLY with float x, y, z and uchar red, green, blue vertices."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[0] == "ply" and header[1] == "format binary_little_endian 1.0"
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    props = [tuple(line.split()[1:]) for line in header if line.startswith("property")]
    assert props == [("float", "x"), ("float", "y"), ("float", "z"),
                     ("uchar", "red"), ("uchar", "green"), ("uchar", "blue")]
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    assert len(data) - end == count * dtype.itemsize
    return header, np.frombuffer(data[end:], dtype=dtype, count=count)


def test_write_ply_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    points = rng.normal(size=(57, 3)).astype(np.float32)
    colors = rng.integers(0, 256, (57, 3), dtype=np.uint8)
    path = tmp_path / "sub" / "cloud.ply"
    write_ply(path, points, colors)
    _, vertex = read_ply(path)
    np.testing.assert_array_equal(np.stack([vertex["x"], vertex["y"], vertex["z"]], 1), points)
    np.testing.assert_array_equal(np.stack([vertex["red"], vertex["green"], vertex["blue"]], 1), colors)
    assert [p.name for p in path.parent.iterdir()] == ["cloud.ply"]  # no temporary file left behind
    write_ply(tmp_path / "empty.ply", np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    assert len(read_ply(tmp_path / "empty.ply")[1]) == 0


def test_point_cloud_respects_max_depth_and_ray_geometry() -> None:
    h, w = 6, 16
    inv = np.full((h, w), 1 / 10.0, np.float32)  # 10 m
    inv[:, : w // 4] = 1 / 100.0  # 100 m: beyond the default 50 m
    inv[0, -1] = 0.0  # infinity
    inv[1, -1] = np.nan
    colors = np.arange(h * w * 3, dtype=np.int64).reshape(h, w, 3) % 256
    points, cols = point_cloud(inv, colors.astype(np.uint8), phi_deg=45.0)
    expected = h * (w - w // 4) - 2
    assert points.shape == (expected, 3) and points.dtype == np.float32 and cols.shape == (expected, 3)
    np.testing.assert_allclose(np.linalg.norm(points, axis=1), 10.0, rtol=1e-5)  # depth along unit rays
    keep = (inv > 1 / 50.0) & np.isfinite(inv)
    np.testing.assert_allclose(points, (spherical_rays(h, w, 45.0).numpy()[keep] * 10.0), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(cols, colors[keep])
    assert len(point_cloud(inv, colors.astype(np.uint8), 45.0, max_depth=200.0)[0]) == h * w - 2


# ---------------------------------------------------------------------------------------------- callback


class RecordingTB(TensorBoardLogger):
    """A TensorBoardLogger that records add_image calls instead of needing tensorboard installed."""

    def __init__(self) -> None:  # noqa: D107 - skip the real logger's set-up on purpose
        self.calls: list[tuple[str, np.ndarray, int, str]] = []

    @property
    def experiment(self) -> SimpleNamespace:
        return SimpleNamespace(add_image=lambda tag, img, global_step, dataformats: self.calls.append(
            (tag, img, global_step, dataformats)))


class FakeModule(torch.nn.Module):
    """A LightningModule stand-in: ``module(images, grids_for(name))`` -> [B, 1, H, W] index ramps."""

    num_invdepth = 16

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[str] = []

    def grids_for(self, name: str) -> str:
        self.calls.append(name)
        return name

    def forward(self, images: torch.Tensor, grids: str) -> torch.Tensor:
        return torch.linspace(0, 15, 32).expand(images.shape[0], 1, 8, 32).clone()


def fake_batch(b: int = 2, with_gt: bool = True) -> dict:
    images = torch.randn(b, 4, 1, *IMG_SIZE)
    valid = torch.zeros(b, 8, 32, dtype=torch.bool)
    if with_gt:
        valid[:, 2:6] = True
    return {"images": images, "gt": torch.full((b, 8, 32), 5.0), "valid": valid, "dataset": ["tiny"] * b,
            "frame": list(range(b))}


def test_visualization_callback_writes_and_logs(tmp_path: Path) -> None:
    tb = RecordingTB()
    trainer = SimpleNamespace(sanity_checking=False, is_global_zero=True, current_epoch=2, global_step=7,
                              default_root_dir=str(tmp_path), loggers=[tb])
    module = FakeModule()
    cb = VisualizationCallback(every_n_epochs=1, max_images=1)
    cb.on_validation_batch_end(trainer, module, None, fake_batch(), 0, 0)
    cb.on_validation_batch_end(trainer, module, None, fake_batch(), 1, 0)  # only batch 0 is drawn
    cb.on_validation_epoch_end(trainer, module)
    assert module.calls == ["tiny"]
    path = tmp_path / "vis" / "epoch002_tiny.png"
    img = read_image(path)
    # montage (48x64 rescaled to the 3 panels' height 24 -> 24x32) | prediction, GT, error (8x32 each)
    assert img.shape == (24, 32 + 32, 3)
    assert len(tb.calls) == 1 and tb.calls[0][0] == "val/vis/tiny" and tb.calls[0][2] == 7
    assert np.array_equal(tb.calls[0][1], img) and tb.calls[0][3] == "HWC"
    # without valid GT: prediction panel only
    cb.on_validation_batch_end(trainer, module, None, fake_batch(with_gt=False), 0, 0)
    trainer.current_epoch = 3
    cb.on_validation_epoch_end(trainer, module)
    assert read_image(tmp_path / "vis" / "epoch003_tiny.png").shape[0] == 8


def test_visualization_callback_uses_outputs_and_respects_schedule(tmp_path: Path) -> None:
    trainer = SimpleNamespace(sanity_checking=False, is_global_zero=True, current_epoch=0, global_step=0,
                              default_root_dir=str(tmp_path), loggers=[])
    module = FakeModule()
    cb = VisualizationCallback(every_n_epochs=2, max_images=2)
    cb.on_validation_batch_end(trainer, module, None, fake_batch(), 0, 0)  # epoch 0 of every 2: skipped
    cb.on_validation_epoch_end(trainer, module)
    trainer.current_epoch, trainer.sanity_checking = 1, True  # sanity check: skipped
    cb.on_validation_batch_end(trainer, module, None, fake_batch(), 0, 0)
    cb.on_validation_epoch_end(trainer, module)
    assert not (tmp_path / "vis").exists() and module.calls == []
    trainer.sanity_checking = False
    trainer.is_global_zero = False  # other ranks never draw
    cb.on_validation_batch_end(trainer, module, None, fake_batch(), 0, 0)
    cb.on_validation_epoch_end(trainer, module)
    assert not (tmp_path / "vis").exists()
    trainer.is_global_zero = True
    outputs = torch.full((2, 1, 8, 32), 3.0)  # a module whose validation step returns its prediction
    cb.on_validation_batch_end(trainer, module, outputs, fake_batch(), 0, 0)
    cb.on_validation_epoch_end(trainer, module)
    assert module.calls == []  # nothing recomputed
    img = read_image(tmp_path / "vis" / "epoch001_tiny.png")
    assert img.shape[0] == 2 * 24  # max_images=2 samples stacked


def test_visualization_callback_in_a_real_validation(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Through Lightning with RomniStereoModule (whose validation step returns None): the prediction is recomputed
    and the figure lands in <default_root_dir>/vis/."""
    monkeypatch.setenv("ROMNI_CACHE_DIR", str(tmp_path / "cache"))
    size, equi, n_inv = (48, 64), (16, 64), 16
    f = 12.0
    cams = tuple(
        OcamCamera(cam_id=i + 1, poly=(-f, 0.0, 0.0), inv_poly=(f * math.pi / 2, f),
                   center=((size[0] - 1) / 2, (size[1] - 1) / 2), affine=(1.0, 0.0, 0.0), image_size=size,
                   max_fov_deg=220.0, pose=tuple(p))
        for i, p in enumerate([[0, 0, 0, 0, 0, 0.5], [0, math.pi / 2, 0, 0.5, 0, 0], [0, math.pi, 0, 0, 0, -0.5],
                               [0, -math.pi / 2, 0, -0.5, 0, 0]])
    )
    doc = Rig(cams, 0.5, {"img_fmt": "cam%d/%05d.png", "start": 1, "step": 1, "end": 3}).to_config()
    doc["synthetic"] = {"splits": {"train": [[1, 1]], "val": [[2, 2]], "test": [[3, 3]]}}
    root = tmp_path / "data" / "tiny"
    root.mkdir(parents=True)
    (root / "config.yaml").write_text(yaml.safe_dump(doc))
    rng = np.random.default_rng(0)
    for frame in (1, 2, 3):
        for cam in range(1, 5):
            write_image(root / f"cam{cam}" / f"{frame:05d}.png", rng.integers(0, 256, size, dtype=np.uint8))
        write_invdepth(root / "omnidepth_gt_64" / f"{frame:05d}.tiff",
                       rng.uniform(0.05, 2.0, (32, 64)).astype(np.float32))
    dm = OmniMVSDataModule(root=tmp_path / "data", train_sets=["tiny"], test_sets=["tiny"], equirect_size=equi,
                           num_invdepth=n_inv, augment=False, num_workers=0, cache_dir=tmp_path / "cache")
    net = {"_target_": "romnistereo.model.RomniStereo", "base_channel": 4, "num_invdepth": n_inv, "iters": 2}
    module = RomniStereoModule(net=net, eval_iters=2)
    trainer = L.Trainer(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=str(tmp_path / "run"),
                        callbacks=[VisualizationCallback()])
    trainer.validate(module, datamodule=dm)
    img = read_image(tmp_path / "run" / "vis" / "epoch000_tiny.png")
    # montage 96x128 rescaled to the 3 panels' height 48 -> 48x64, then prediction / GT / error at 16x64
    assert img.shape == (3 * equi[0], 64 + equi[1], 3)


def test_visualization_callback_logs_to_offline_wandb(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The default logger is wandb offline: its image logging needs Pillow, a core dependency for that reason
    (without it the first validation of `romni-train` crashed in a plain `pip install -e .`)."""
    from lightning.pytorch.loggers import WandbLogger

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    logger = WandbLogger(project="romni-test", save_dir=str(tmp_path), offline=True)
    trainer = SimpleNamespace(sanity_checking=False, is_global_zero=True, current_epoch=0, global_step=3,
                              default_root_dir=str(tmp_path / "run"), loggers=[logger])
    module = FakeModule()
    cb = VisualizationCallback(every_n_epochs=1, max_images=1)
    cb.on_validation_batch_end(trainer, module, None, fake_batch(), 0, 0)
    cb.on_validation_epoch_end(trainer, module)
    logger.experiment.finish()
    expected = read_image(tmp_path / "run" / "vis" / "epoch000_tiny.png")
    logged = [p for p in (tmp_path / "wandb").rglob("*.png") if "media" in p.parts]
    assert len(logged) == 1, logged
    assert np.array_equal(read_image(logged[0]), expected)
