"""Pictures and point clouds of predictions: colour maps, error maps, fisheye montages, panoramas, PLY files.

numpy + OpenCV only (no matplotlib / open3d), so that it runs in a training process and on headless machines.
Every image returned here is ``[H, W, 3] uint8 RGB``. Conventions follow the official ``dataset.py``
(``makeVisImage``, ``getPanorama``, ``writePointCloud``); see :mod:`romnistereo.geometry.sweep` for the panorama.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import cv2
import numpy as np
import torch

from romnistereo.atomic import atomic_write
from romnistereo.geometry import Rig, spherical_rays

#: Inverse depths below this (1/m, i.e. beyond 1000 km) are clamped before taking 1/x: no inf, no division by 0.
MIN_RENDER_INVDEPTH = 1e-6
#: The official panorama only samples a camera up to 0.05 rad inside its FoV rim, where the lens is least reliable.
FOV_MARGIN_RAD = 0.05
#: The official point cloud keeps points nearer than this (m).
DEFAULT_MAX_DEPTH = 50.0


def _apply_colormap(unit: np.ndarray, colormap: int, mask: np.ndarray) -> np.ndarray:
    """[H, W] values in [0, 1] -> [H, W, 3] uint8 RGB through an OpenCV colour map; black where ``mask`` is False."""
    grey = (np.clip(unit, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(grey, colormap), cv2.COLOR_BGR2RGB)
    rgb[~mask] = 0
    return rgb


def colorize_invdepth(
    invdepth: np.ndarray, max_invdepth: float, min_invdepth: float = 0.0, colormap: int = cv2.COLORMAP_TURBO
) -> np.ndarray:
    """Colour-map an inverse-depth panorama: near (large inverse depth) is warm (red), far is cold (blue).

    Args:
        invdepth: [H, W] inverse depth (1/m); any array proportional to it (e.g. the sweep index) works with the
            matching ``max_invdepth`` (e.g. ``N - 1``).
        max_invdepth: value mapped to the warm end (e.g. ``1 / min_depth``); larger values saturate.
        min_invdepth: value mapped to the cold end.
        colormap: an OpenCV colour map id.

    Returns:
        [H, W, 3] uint8 RGB; black where the input is NaN or inf.
    """
    inv = np.asarray(invdepth, dtype=np.float64)
    if inv.ndim != 2:
        raise ValueError(f"invdepth must be [H, W], got shape {inv.shape}")
    finite = np.isfinite(inv)
    span = max(float(max_invdepth) - float(min_invdepth), 1e-12)
    unit = np.where(finite, (inv - float(min_invdepth)) / span, 0.0)
    return _apply_colormap(unit, colormap, finite)


def error_map(
    pred_idx: np.ndarray, gt_idx: np.ndarray, valid: np.ndarray, max_error: float = 10.0,
    colormap: int = cv2.COLORMAP_JET,
) -> np.ndarray:
    """Absolute inverse-depth-index error as colours (the official ``colorMap('jet', err, 0, 10)``).

    Args:
        pred_idx, gt_idx: [H, W] inverse-depth index (sweep units 0..N-1).
        valid: [H, W] bool, where the GT may be used.
        max_error: error (index units) at the hot end of the map; larger errors saturate.

    Returns:
        [H, W, 3] uint8 RGB, black where not valid (or where either input is not finite).
    """
    pred = np.asarray(pred_idx, dtype=np.float64)
    gt = np.asarray(gt_idx, dtype=np.float64)
    mask = np.asarray(valid, dtype=bool)
    if pred.shape != gt.shape or pred.shape != mask.shape or pred.ndim != 2:
        raise ValueError(f"pred {pred.shape}, gt {gt.shape} and valid {mask.shape} must be the same [H, W]")
    with np.errstate(invalid="ignore"):
        err = np.abs(pred - gt)
    mask = mask & np.isfinite(err)
    unit = np.where(mask, err / max(float(max_error), 1e-12), 0.0)
    return _apply_colormap(unit, colormap, mask)


def _as_rgb_stack(images: np.ndarray | torch.Tensor) -> np.ndarray:
    """[4, H, W] grey or [4, H, W, 3] / [4, H, W, 1] uint8 -> [4, H, W, 3] uint8."""
    arr = images.detach().cpu().numpy() if isinstance(images, torch.Tensor) else np.asarray(images)
    if arr.ndim == 3:
        arr = arr[..., None]
    if arr.ndim != 4 or arr.shape[-1] not in (1, 3):
        raise ValueError(f"expected [4, H, W], [4, H, W, 1] or [4, H, W, 3] images, got shape {arr.shape}")
    if arr.shape[-1] == 1:
        arr = np.repeat(arr, 3, axis=-1)
    return arr.astype(np.uint8, copy=False)


def fisheye_montage(raw_images: np.ndarray | torch.Tensor, fov_masks: np.ndarray | None = None) -> np.ndarray:
    """The four fisheyes in a 2 x 2 grid, ``front | right`` over ``left | back`` (the official ``makeVisImage``).

    Args:
        raw_images: [4, H, W, 3] (or [4, H, W] grey) uint8, cameras front, right, back, left (cam1..cam4).
        fov_masks: [4, H, W] bool, True *inside* each camera's FoV (``OcamCamera.fov_mask()``, i.e. the complement
            of a dataset's ``invalid_masks``); pixels outside are black. None keeps every pixel.

    Returns:
        [2H, 2W, 3] uint8 RGB.
    """
    imgs = _as_rgb_stack(raw_images).copy()
    if imgs.shape[0] != 4:
        raise ValueError(f"expected 4 cameras, got {imgs.shape[0]}")
    if fov_masks is not None:
        masks = np.asarray(fov_masks, dtype=bool)
        if masks.shape != imgs.shape[:3]:
            raise ValueError(f"fov_masks {masks.shape} do not match the images {imgs.shape[:3]}")
        imgs[~masks] = 0
    top = np.concatenate([imgs[0], imgs[1]], axis=1)
    bottom = np.concatenate([imgs[3], imgs[2]], axis=1)
    return np.concatenate([top, bottom], axis=0)


def normalized_to_uint8(images: np.ndarray | torch.Tensor, sigmas: float = 2.5) -> tuple[np.ndarray, np.ndarray]:
    """Network inputs back to displayable images.

    The data pipeline normalises every camera to zero mean and unit variance inside its FoV and writes 0 outside,
    so ``[-sigmas, +sigmas]`` is mapped linearly to ``[0, 255]``.

    Args:
        images: [4, C, H, W] float normalised images (C = 1 grey or 3 RGB).

    Returns:
        rgb: [4, H, W, 3] uint8; fov: [4, H, W] bool, True where any channel is non-zero (inside the FoV).
    """
    arr = images.detach().float().cpu().numpy() if isinstance(images, torch.Tensor) else np.asarray(images, np.float32)
    if arr.ndim != 4 or arr.shape[1] not in (1, 3):
        raise ValueError(f"expected [4, C, H, W] images with C = 1 or 3, got shape {arr.shape}")
    fov = np.any(arr != 0, axis=1)
    scaled = np.clip((arr + sigmas) / (2.0 * sigmas) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    rgb = np.moveaxis(scaled, 1, -1)
    if rgb.shape[-1] == 1:
        rgb = np.repeat(rgb, 3, axis=-1)
    return np.ascontiguousarray(rgb), fov


def compose_figure(montage: np.ndarray, panels: Sequence[np.ndarray]) -> np.ndarray:
    """The montage (rescaled to the panels' total height) left of the panels stacked top to bottom.

    Args:
        montage: [h, w, 3] uint8 (e.g. :func:`fisheye_montage`).
        panels: [H, W, 3] uint8 panorama-sized images (prediction, GT, error ...), all of the same width.

    Returns:
        [sum H, w' + W, 3] uint8 RGB.
    """
    if not panels:
        raise ValueError("compose_figure needs at least one panel")
    column = np.concatenate(list(panels), axis=0)
    height = column.shape[0]
    width = max(1, int(round(montage.shape[1] * height / montage.shape[0])))
    interp = cv2.INTER_AREA if height < montage.shape[0] else cv2.INTER_LINEAR
    left = cv2.resize(montage, (width, height), interpolation=interp)
    return np.concatenate([left, column], axis=1)


def render_panorama(
    raw_images: np.ndarray | torch.Tensor, invdepth: np.ndarray, rig: Rig, phi_deg: float = 45.0
) -> np.ndarray:
    """The panorama seen from the rig centre, textured from the fisheyes at the predicted depth.

    Every panorama pixel's 3-D point (``ray / invdepth``, the ray from :func:`spherical_rays`) is projected into each
    camera and sampled bilinearly; the colour is the mean over the cameras that see it within
    ``max_theta - 0.05`` rad of the optical axis and inside the image (the official ``getPanorama``; the in-image
    test is ours: the official code would average in the zeros ``grid_sample`` returns there).

    Args:
        raw_images: [4, H_img, W_img, 3] (or [4, H_img, W_img]) uint8, the images as stored (cam1..cam4).
        invdepth: [H, W] inverse depth (1/m); values under :data:`MIN_RENDER_INVDEPTH` (or NaN) are clamped to it.
        rig: the calibration of the images.
        phi_deg: latitude range of the panorama (deg).

    Returns:
        [H, W, 3] uint8 RGB; black where no camera sees the point.
    """
    imgs = _as_rgb_stack(raw_images)
    if imgs.shape[0] != len(rig.cameras):
        raise ValueError(f"{imgs.shape[0]} images for a rig of {len(rig.cameras)} cameras")
    if tuple(imgs.shape[1:3]) != tuple(rig.image_size):
        raise ValueError(f"images are {imgs.shape[1]}x{imgs.shape[2]}, the rig's image_size is {rig.image_size}")
    inv = np.asarray(invdepth, dtype=np.float64)
    if inv.ndim != 2:
        raise ValueError(f"invdepth must be [H, W], got shape {inv.shape}")
    h, w = inv.shape
    inv = np.maximum(np.nan_to_num(inv, nan=MIN_RENDER_INVDEPTH, neginf=MIN_RENDER_INVDEPTH), MIN_RENDER_INVDEPTH)
    points = spherical_rays(h, w, phi_deg) * torch.from_numpy(1.0 / inv)[..., None]  # [H, W, 3] rig frame, m
    total = np.zeros((h, w, 3), np.float64)
    count = np.zeros((h, w), np.int32)
    for cam, img in zip(rig.cameras, imgs):
        local = cam.rig2cam.apply(points)  # [H, W, 3] camera frame
        pixels, _ = cam.ray_to_pixel(local, refine=True)
        theta = torch.atan2(torch.linalg.vector_norm(local[..., :2], dim=-1), local[..., 2])  # from the optical axis
        px = pixels.numpy()
        with np.errstate(invalid="ignore"):
            seen = (
                (theta.numpy() <= cam.max_theta - FOV_MARGIN_RAD)
                & np.isfinite(px).all(axis=-1)
                & (px[..., 0] >= 0) & (px[..., 0] <= cam.width - 1)
                & (px[..., 1] >= 0) & (px[..., 1] <= cam.height - 1)
            )
        # cv2.remap's pixel convention (centre of the top-left pixel at 0) is the calibration's and the official
        # grid_sample(align_corners=True) one; float input avoids rounding twice.
        map_x = np.where(seen, px[..., 0], -1.0).astype(np.float32)
        map_y = np.where(seen, px[..., 1], -1.0).astype(np.float32)
        sampled = cv2.remap(img.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        total[seen] += sampled[seen]
        count[seen] += 1
    pano = np.zeros((h, w, 3), np.uint8)
    hit = count > 0
    pano[hit] = np.clip(np.round(total[hit] / count[hit, None]), 0, 255).astype(np.uint8)
    return pano


def point_cloud(
    invdepth: np.ndarray, colors: np.ndarray, phi_deg: float = 45.0, max_depth: float = DEFAULT_MAX_DEPTH
) -> tuple[np.ndarray, np.ndarray]:
    """The panorama's pixels as coloured 3-D points in the rig frame (the official ``writePointCloud``).

    Args:
        invdepth: [H, W] inverse depth (1/m).
        colors: [H, W, 3] uint8 RGB, e.g. :func:`render_panorama`.
        phi_deg: latitude range of the panorama (deg).
        max_depth: points at this depth (m) or farther, and non-finite or non-positive inverse depths, are dropped.

    Returns:
        points: [M, 3] float32 (m); colors: [M, 3] uint8.
    """
    inv = np.asarray(invdepth, dtype=np.float64)
    cols = np.asarray(colors)
    if inv.ndim != 2 or cols.shape != (*inv.shape, 3):
        raise ValueError(f"invdepth [H, W] and colors [H, W, 3] expected, got {inv.shape} and {cols.shape}")
    with np.errstate(invalid="ignore"):
        keep = np.isfinite(inv) & (inv > 1.0 / float(max_depth))  # depth < max_depth without dividing by 0
    rays = spherical_rays(inv.shape[0], inv.shape[1], phi_deg).numpy()
    points = rays[keep] / inv[keep][:, None]
    return points.astype(np.float32), cols[keep].astype(np.uint8)


def write_ply(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray) -> None:
    """Write a coloured point cloud as a binary little-endian PLY (float x, y, z; uchar red, green, blue).

    Args:
        path: output file; it appears atomically (a temporary file in the same folder renamed into place).
        points: [M, 3] positions (m).
        colors: [M, 3] uint8 RGB.
    """
    pts = np.asarray(points, dtype=np.float32)
    cols = np.asarray(colors)
    if pts.ndim != 2 or pts.shape[1] != 3 or cols.shape != pts.shape:
        raise ValueError(f"points and colors must both be [M, 3], got {pts.shape} and {cols.shape}")
    vertex = np.empty(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                        ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vertex["x"], vertex["y"], vertex["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    vertex["red"], vertex["green"], vertex["blue"] = (cols[:, i].astype(np.uint8) for i in range(3))
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment romnistereo point cloud (rig frame, metres)\n"
        f"element vertex {len(pts)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertex.tobytes())
