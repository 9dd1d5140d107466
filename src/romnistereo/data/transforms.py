"""Input preprocessing and training augmentations of the four fisheye images (numpy / OpenCV only).

Preprocessing follows the official loader (``dataset.py: loadImages`` with ``utils/image.py``):

1. grey input (the default): an RGB image becomes the mean of its three channels, *truncated* back to uint8
   (``rgb2gray(channel_wise_mean=True)`` casts the float mean to the input dtype; the published weights were
   trained on that, so rounding would shift the inputs by up to 2/3 of a grey level);
   RGB input: grey images are tiled to three channels;
2. zero-mean, unit-variance normalisation over the pixels inside the camera's FoV, per channel, in float32 with
   the population std (``np.nanstd``, ddof=0); pixels outside the FoV are set to 0.

Deliberate difference: the official ``loadImages`` normalises all four images with ``self.ocams[i].invalid_mask``
after a loop that left ``i == 3``, i.e. with the *left* camera's mask for every camera. We use each camera's own
mask (:func:`preprocess_images` takes one mask per image). On the OmniMVS rigs the four masks are nearly equal, so
the difference is small, but on a rig whose masks differ the official statistics mix in out-of-FoV pixels.

Augmentations reproduce the official ``Augmentor`` (torchvision ``ColorJitter`` on PIL images, then an occlusion
eraser) without torchvision or PIL. Every random draw comes from an explicit :class:`numpy.random.Generator`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

#: (height, width) at which the official eraser bounds (50-100 px) were chosen: the OmniMVS fisheye images.
ERASER_REFERENCE_SIZE = (768, 800)

# ---------------------------------------------------------------------------------------------- preprocessing


def rgb_to_grey(image: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 RGB -> [H, W] uint8: the channel mean truncated toward zero (the official ``rgb2gray``).

    The integer floor of the exact channel sum / 3 equals the official ``np.mean(float64).astype(uint8)``: the
    float64 mean of three uint8 values is exact for multiples of 3 and never rounds across an integer otherwise.
    """
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"rgb_to_grey expects [H, W, 3], got {image.shape}")
    return (image.astype(np.uint16).sum(axis=2) // 3).astype(np.uint8)


def select_channels(image: np.ndarray, use_rgb: bool) -> np.ndarray:
    """The network input channels of one uint8 image: [H, W] grey (``use_rgb=False``) or [H, W, 3] RGB.

    RGB images become grey by :func:`rgb_to_grey`; grey images are tiled to three channels when RGB is asked for.
    """
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=2) if use_rgb else image
    if image.ndim == 3 and image.shape[2] == 3:
        return image if use_rgb else rgb_to_grey(image)
    raise ValueError(f"expected an [H, W] grey or [H, W, 3] RGB image, got shape {image.shape}")


def normalize_image(image: np.ndarray, invalid_mask: np.ndarray) -> np.ndarray:
    """Zero-mean, unit-variance per channel over the pixels inside the FoV; 0 outside.

    Args:
        image: [H, W] or [H, W, C] uint8 (or any real dtype).
        invalid_mask: [H, W] bool, True outside the camera's FoV.

    Returns:
        [C, H, W] float32 (C = 1 for a 2-D image). Statistics are float32 mean and population std (ddof=0) as the
        official ``normalizeImage``; a channel that is constant inside the FoV (std 0) becomes all zeros instead
        of NaN, so a blank camera cannot poison a batch.
    """
    img = image[..., None] if image.ndim == 2 else image
    if img.shape[:2] != invalid_mask.shape:
        raise ValueError(f"image {img.shape[:2]} and invalid mask {invalid_mask.shape} differ in size")
    inside = ~invalid_mask.astype(bool, copy=False)
    if not inside.any():
        raise ValueError("the camera's invalid mask covers the whole image: no pixel inside the FoV to normalise")
    h, w, c = img.shape
    out = np.zeros((c, h, w), dtype=np.float32)
    for ch in range(c):
        vals = img[..., ch][inside].astype(np.float32)
        mean = vals.mean(dtype=np.float32)
        std = vals.std(dtype=np.float32)
        if std > 0:
            out[ch][inside] = (vals - mean) / std
    return out


def preprocess_images(
    images: Sequence[np.ndarray], invalid_masks: Sequence[np.ndarray] | np.ndarray, use_rgb: bool = False
) -> np.ndarray:
    """The network input of one rig frame.

    Args:
        images: four uint8 images, [H, W] grey or [H, W, 3] RGB (camera order front, right, back, left).
        invalid_masks: four [H, W] bool masks, True outside each camera's FoV; camera ``i`` uses mask ``i``.
        use_rgb: three input channels instead of one.

    Returns:
        [4, C, H, W] float32, C = 3 if ``use_rgb`` else 1.
    """
    if len(images) != len(invalid_masks):
        raise ValueError(f"{len(images)} images but {len(invalid_masks)} invalid masks")
    return np.stack([normalize_image(select_channels(img, use_rgb), m) for img, m in zip(images, invalid_masks)])


def to_rgb(image: np.ndarray) -> np.ndarray:
    """[H, W] or [H, W, 3] uint8 -> [H, W, 3] uint8 (grey tiled), for visualisation."""
    return np.repeat(image[..., None], 3, axis=2) if image.ndim == 2 else image


# ---------------------------------------------------------------------------------------------- augmentation


@dataclass(frozen=True)
class AugmentOptions:
    """The official ``Augmentor``'s settings.

    Attributes:
        brightness, contrast: jitter strengths ``s``; factors are uniform in ``[max(0, 1-s), 1+s]``.
        saturation: factor range.
        hue: shift range ``[-hue, hue]`` as a fraction of the hue circle (official ``0.5 / 3.14``).
        gamma: ``(gamma_min, gamma_max, gain_min, gain_max)`` of the official ``AdjustGamma`` (identity: 1s).
        asymmetric_prob: probability of independent jitter per image; otherwise one draw for all four.
        eraser_prob: probability of erasing rectangles in :attr:`eraser_cameras` (one draw for both).
        eraser_cameras: 0-based camera indices erased (official: 1 and 3, the right and left cameras).
        eraser_bounds: rectangle side range ``[lo, hi)`` in pixels at :data:`ERASER_REFERENCE_SIZE`; scaled by
            image height (rows) and width (columns) for other sizes.
        eraser_count: inclusive range of rectangles per camera (official 1-2).
    """

    brightness: float = 0.4
    contrast: float = 0.4
    saturation: tuple[float, float] = (0.6, 1.4)
    hue: float = 0.5 / 3.14
    gamma: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    asymmetric_prob: float = 0.2
    eraser_prob: float = 0.2
    eraser_cameras: tuple[int, ...] = (1, 3)
    eraser_bounds: tuple[int, int] = (50, 100)
    eraser_count: tuple[int, int] = (1, 2)


@dataclass(frozen=True)
class JitterParams:
    """One draw of the photometric jitter.

    Attributes:
        order: permutation of ``(0 brightness, 1 contrast, 2 saturation, 3 hue)``, the order they are applied in
            (torchvision draws it per call too).
        brightness, contrast, saturation: blend factors (1 = identity).
        hue: hue shift as a fraction of the circle, in ``[-0.5, 0.5]``.
        gamma, gain: the gamma curve applied after the jitter (1, 1 = identity).
    """

    order: tuple[int, ...]
    brightness: float
    contrast: float
    saturation: float
    hue: float
    gamma: float = 1.0
    gain: float = 1.0


def sample_jitter_params(rng: np.random.Generator, options: AugmentOptions = AugmentOptions()) -> JitterParams:
    """Draw :class:`JitterParams` as torchvision ``ColorJitter.get_params`` then ``AdjustGamma`` would."""
    b, c = options.brightness, options.contrast
    order = tuple(int(i) for i in rng.permutation(4))
    brightness = float(rng.uniform(max(0.0, 1.0 - b), 1.0 + b))
    contrast = float(rng.uniform(max(0.0, 1.0 - c), 1.0 + c))
    saturation = float(rng.uniform(*options.saturation))
    hue = float(rng.uniform(-options.hue, options.hue))
    gmin, gmax, gain_min, gain_max = options.gamma
    gamma = float(rng.uniform(gmin, gmax))
    gain = float(rng.uniform(gain_min, gain_max))
    return JitterParams(order, brightness, contrast, saturation, hue, gamma, gain)


def _blend(degenerate: np.ndarray | float, image: np.ndarray, factor: float) -> np.ndarray:
    """PIL ``Image.blend(degenerate, image, factor)``: float32 ``d + f (x - d)``, clipped, truncated to uint8."""
    d = np.float32(degenerate) if np.isscalar(degenerate) else degenerate.astype(np.float32)
    out = d + np.float32(factor) * (image.astype(np.float32) - d)
    return np.clip(out, 0.0, 255.0).astype(np.uint8)


def _luma(rgb: np.ndarray) -> np.ndarray:
    """PIL's ``convert("L")``: ITU-R 601-2 luma in fixed point with rounding, [H, W] uint8."""
    r, g, b = (rgb[..., i].astype(np.uint32) for i in range(3))
    return ((r * 19595 + g * 38470 + b * 7471 + 0x8000) >> 16).astype(np.uint8)


def adjust_brightness(image: np.ndarray, factor: float) -> np.ndarray:
    """Multiply by ``factor`` (blend with black), uint8 in and out, any channel count."""
    return _blend(0.0, image, factor)


def adjust_contrast(image: np.ndarray, factor: float) -> np.ndarray:
    """Blend with a uniform image of the mean grey level (rounded, as PIL's ``ImageEnhance.Contrast``)."""
    grey = image if image.ndim == 2 else _luma(image)
    return _blend(float(int(grey.mean() + 0.5)), image, factor)


def adjust_saturation(image: np.ndarray, factor: float) -> np.ndarray:
    """Blend with the image's own luma (``ImageEnhance.Color``); grey images are returned unchanged."""
    if image.ndim == 2:
        return image
    return _blend(_luma(image)[..., None], image, factor)


def adjust_hue(image: np.ndarray, shift: float) -> np.ndarray:
    """Rotate the hue by ``shift`` (fraction of the circle) in 8-bit HSV with wrap-around; grey unchanged.

    torchvision adds ``uint8(shift * 255)`` to PIL's 8-bit hue with overflow; OpenCV's ``HSV_FULL`` conversion
    uses the same 0-255 hue circle (its rounding differs from PIL's by at most a level).
    """
    if image.ndim == 2 or abs(shift) < 1e-12:
        return image
    hsv = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2HSV_FULL)
    hsv[..., 0] = ((hsv[..., 0].astype(np.int32) + int(shift * 255)) % 256).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL)


def adjust_gamma(image: np.ndarray, gamma: float, gain: float = 1.0) -> np.ndarray:
    """torchvision ``adjust_gamma`` on PIL: the table ``int(255.999 * gain * (v/255)**gamma)``, clipped."""
    if gamma == 1.0 and gain == 1.0:
        return image  # the table is the identity then (int(255.999 * v / 255) == v)
    table = np.array([int(255.999 * gain * (v / 255.0) ** gamma) for v in range(256)])
    return np.clip(table, 0, 255).astype(np.uint8)[image]


def color_jitter(image: np.ndarray, params: JitterParams) -> np.ndarray:
    """Apply one :class:`JitterParams` draw to a [H, W] grey or [H, W, 3] RGB uint8 image (uint8 out)."""
    ops = (
        lambda x: adjust_brightness(x, params.brightness),
        lambda x: adjust_contrast(x, params.contrast),
        lambda x: adjust_saturation(x, params.saturation),
        lambda x: adjust_hue(x, params.hue),
    )
    out = image
    for i in params.order:
        out = ops[i](out)
    return adjust_gamma(out, params.gamma, params.gain)


def photometric_augment(
    images: Sequence[np.ndarray], rng: np.random.Generator, options: AugmentOptions = AugmentOptions()
) -> list[np.ndarray]:
    """The official ``color_transform``: with ``asymmetric_prob`` an independent jitter per image, otherwise one.

    In symmetric mode the four images are stacked vertically and jittered as one picture, as the official code
    does: same factors for all four, and the contrast's mean grey is that of the whole stack. Images of different
    channel counts are stacked as RGB (grey tiled).
    """
    if rng.random() < options.asymmetric_prob:
        return [color_jitter(img, sample_jitter_params(rng, options)) for img in images]
    params = sample_jitter_params(rng, options)
    if len({img.ndim for img in images}) > 1:
        images = [to_rgb(img) for img in images]
    heights = np.cumsum([img.shape[0] for img in images])[:-1]
    return list(np.split(color_jitter(np.concatenate(images, axis=0), params), heights, axis=0))


def _scaled_bounds(bounds: tuple[int, int], size: int, reference: int) -> tuple[int, int]:
    """``[lo, hi)`` side range scaled to an image side, keeping at least 1 px and ``hi > lo``."""
    lo = max(1, int(round(bounds[0] * size / reference)))
    return lo, max(lo + 1, int(round(bounds[1] * size / reference)))


def erase_occlusions(
    images: Sequence[np.ndarray], rng: np.random.Generator, options: AugmentOptions = AugmentOptions()
) -> list[np.ndarray]:
    """The official ``eraser_transform``: with ``eraser_prob``, fill 1-2 rectangles in each erased camera.

    Each rectangle has a top-left corner uniform over the image and sides in the scaled ``eraser_bounds``
    (clipped at the image border) and is filled with the image's mean colour per channel, computed once before
    erasing over the whole image and truncated to uint8 (numpy assignment of a float into uint8, as the official).
    Returns new arrays; the inputs are not modified.
    """
    out = [np.array(img, copy=True) for img in images]
    if rng.random() >= options.eraser_prob:
        return out
    ref_h, ref_w = ERASER_REFERENCE_SIZE
    for i in options.eraser_cameras:
        img = out[i]
        h, w = img.shape[:2]
        mean = img.reshape(h * w, -1).mean(axis=0).astype(img.dtype)
        fill = mean[0] if img.ndim == 2 else mean
        lo_y, hi_y = _scaled_bounds(options.eraser_bounds, h, ref_h)
        lo_x, hi_x = _scaled_bounds(options.eraser_bounds, w, ref_w)
        for _ in range(int(rng.integers(options.eraser_count[0], options.eraser_count[1] + 1))):
            x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
            dx, dy = int(rng.integers(lo_x, hi_x)), int(rng.integers(lo_y, hi_y))
            img[y0 : y0 + dy, x0 : x0 + dx] = fill
    return out


def augment_images(
    images: Sequence[np.ndarray], rng: np.random.Generator, options: AugmentOptions = AugmentOptions()
) -> list[np.ndarray]:
    """Photometric jitter then occlusion erasing (the official ``Augmentor.__call__``), uint8 in and out.

    Args:
        images: four uint8 images, [H, W] grey or [H, W, 3] RGB, as read (before grey conversion).
        rng: the only source of randomness; the same generator state gives the same output.
    """
    return erase_occlusions(photometric_augment(images, rng, options), rng, options)
