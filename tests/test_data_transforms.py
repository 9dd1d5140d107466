"""Input preprocessing (grey, normalisation) and the training augmentations."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from romnistereo.data.transforms import (
    AugmentOptions,
    JitterParams,
    adjust_brightness,
    adjust_contrast,
    adjust_hue,
    adjust_saturation,
    augment_images,
    color_jitter,
    erase_occlusions,
    normalize_image,
    photometric_augment,
    preprocess_images,
    rgb_to_grey,
    sample_jitter_params,
    select_channels,
)

#: Options with the photometric jitter switched off (every factor exactly 1), to isolate the eraser.
NO_JITTER = AugmentOptions(brightness=0.0, contrast=0.0, saturation=(1.0, 1.0), hue=0.0)


def disc_mask(h: int, w: int, radius: float, cx: float | None = None) -> np.ndarray:
    """[h, w] bool invalid mask: True outside a disc."""
    yy, xx = np.mgrid[:h, :w]
    cx = (w - 1) / 2 if cx is None else cx
    return (yy - (h - 1) / 2) ** 2 + (xx - cx) ** 2 > radius**2


def random_images(rng: np.random.Generator, n: int = 4, shape: tuple[int, ...] = (48, 50, 3)) -> list[np.ndarray]:
    return [rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(n)]


# ---------------------------------------------------------------------------------------------- grey / RGB


def test_grey_is_truncated_channel_mean() -> None:
    img = np.array([[[1, 2, 2], [255, 255, 254], [0, 0, 2]]], dtype=np.uint8)
    assert rgb_to_grey(img).tolist() == [[1, 254, 0]]  # means 1.667, 254.667, 0.667: truncated, not rounded


def test_grey_matches_official_float_mean_cast() -> None:
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    official = np.mean(img.astype(np.float64), axis=2).astype(np.uint8)
    assert np.array_equal(rgb_to_grey(img), official)
    assert not np.array_equal(rgb_to_grey(img), np.round(img.mean(axis=2)).astype(np.uint8))


def test_select_channels() -> None:
    grey = np.arange(12, dtype=np.uint8).reshape(3, 4)
    tiled = select_channels(grey, use_rgb=True)
    assert tiled.shape == (3, 4, 3) and all(np.array_equal(tiled[..., c], grey) for c in range(3))
    assert select_channels(grey, use_rgb=False) is grey
    rgb = np.stack([grey, grey + 1, grey + 2], axis=2)
    assert select_channels(rgb, use_rgb=True) is rgb
    assert np.array_equal(select_channels(rgb, use_rgb=False), grey + 1)


# ---------------------------------------------------------------------------------------------- normalisation


@pytest.mark.parametrize("shape", [(40, 44), (40, 44, 3)])
def test_normalisation_inside_fov(shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, shape, dtype=np.uint8)
    mask = disc_mask(40, 44, 15)
    out = normalize_image(img, mask)
    c = 1 if len(shape) == 2 else 3
    assert out.shape == (c, 40, 44) and out.dtype == np.float32
    for ch in range(c):
        inside = out[ch][~mask]
        assert abs(inside.mean()) < 1e-5 and abs(inside.std() - 1) < 1e-5
        assert np.all(out[ch][mask] == 0)
        # per channel, against the official formula (nan-masked float32 nanmean / nanstd)
        ref = img[..., ch] if img.ndim == 3 else img
        f = ref.astype(np.float32)
        f[mask] = np.nan
        expected = (f - np.nanmean(f)) / np.nanstd(f)
        np.testing.assert_allclose(out[ch][~mask], expected[~mask], rtol=1e-5, atol=1e-5)


def test_normalisation_of_flat_image_is_zero_not_nan() -> None:
    out = normalize_image(np.full((8, 8), 7, np.uint8), disc_mask(8, 8, 3))
    assert np.all(out == 0)


def test_normalisation_uses_each_cameras_own_mask() -> None:
    """Fails under the official stale-loop-variable bug (every camera normalised with the last camera's mask)."""
    rng = np.random.default_rng(2)
    h, w = 30, 60
    masks = [disc_mask(h, w, 12, cx) for cx in (12.0, 25.0, 35.0, 47.0)]  # four different FoVs
    images = []
    for m in masks:
        img = rng.integers(0, 100, (h, w), dtype=np.uint8)
        img[m] = 255  # bright outside the FoV: would skew the statistics if another mask were used
        images.append(img)
    out = preprocess_images(images, masks)
    assert out.shape == (4, 1, h, w)
    for i, m in enumerate(masks):
        assert np.all(out[i, 0][m] == 0), f"camera {i}: non-zero outside its own FoV"
        assert abs(out[i, 0][~m].mean()) < 1e-5 and abs(out[i, 0][~m].std() - 1) < 1e-5
    buggy = preprocess_images(images, [masks[3]] * 4)
    assert not np.allclose(buggy[0], out[0])


def test_preprocess_rgb_and_grey_tiling() -> None:
    rng = np.random.default_rng(3)
    masks = [disc_mask(20, 20, 8)] * 4
    grey = [rng.integers(0, 256, (20, 20), dtype=np.uint8) for _ in range(4)]
    out = preprocess_images(grey, masks, use_rgb=True)
    assert out.shape == (4, 3, 20, 20)
    assert np.array_equal(out[:, 0], out[:, 2])
    rgb = [rng.integers(0, 256, (20, 20, 3), dtype=np.uint8) for _ in range(4)]
    out = preprocess_images(rgb, masks, use_rgb=False)
    np.testing.assert_array_equal(out[1], normalize_image(rgb_to_grey(rgb[1]), masks[1]))


# ---------------------------------------------------------------------------------------------- jitter semantics


def test_brightness_multiplies_and_truncates() -> None:
    img = np.array([[10, 100, 200]], np.uint8)
    assert adjust_brightness(img, 1.5).tolist() == [[15, 150, 255]]
    assert adjust_brightness(img, 0.33).tolist() == [[3, 33, 66]]  # 3.3, 33, 66 -> truncated


def test_contrast_blends_with_mean_grey() -> None:
    img = np.array([[0, 100, 200]], np.uint8)  # mean 100
    assert adjust_contrast(img, 0.0).tolist() == [[100, 100, 100]]
    assert adjust_contrast(img, 0.5).tolist() == [[50, 100, 150]]


def test_saturation_blends_with_luma_and_hue_rotates() -> None:
    red = np.zeros((2, 2, 3), np.uint8)
    red[..., 0] = 255
    grey = adjust_saturation(red, 0.0)
    assert np.all(grey == grey[..., :1]) and abs(int(grey[0, 0, 0]) - 76) <= 1  # 0.299 * 255
    assert np.array_equal(adjust_saturation(red, 1.0), red)
    cyan = adjust_hue(red, 0.5)
    assert cyan[0, 0, 0] < 10 and cyan[0, 0, 1] > 240 and cyan[0, 0, 2] > 240
    g = np.full((3, 3), 80, np.uint8)
    assert adjust_hue(g, 0.3) is g and adjust_saturation(g, 0.2) is g  # no-ops on grey, as PIL "L"


def test_color_jitter_order_matters_and_identity() -> None:
    img = np.random.default_rng(4).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    ident = JitterParams((0, 1, 2, 3), 1.0, 1.0, 1.0, 0.0)
    assert np.array_equal(color_jitter(img, ident), img)
    a = color_jitter(img, JitterParams((0, 1, 2, 3), 1.4, 0.6, 1.0, 0.0))
    b = color_jitter(img, JitterParams((1, 0, 2, 3), 1.4, 0.6, 1.0, 0.0))
    assert not np.array_equal(a, b)


def test_jitter_params_ranges() -> None:
    rng = np.random.default_rng(5)
    opts = AugmentOptions()
    for _ in range(200):
        p = sample_jitter_params(rng, opts)
        assert sorted(p.order) == [0, 1, 2, 3]
        assert 0.6 <= p.brightness <= 1.4 and 0.6 <= p.contrast <= 1.4 and 0.6 <= p.saturation <= 1.4
        assert abs(p.hue) <= 0.5 / 3.14 and p.gamma == 1.0 and p.gain == 1.0


# ---------------------------------------------------------------------------------------------- augmentation


@pytest.mark.parametrize("shape", [(48, 50, 3), (48, 50)])
def test_augmentation_deterministic_given_seed_and_uint8(shape: tuple[int, ...]) -> None:
    images = random_images(np.random.default_rng(6), shape=shape)
    copies = [i.copy() for i in images]
    opts = AugmentOptions(asymmetric_prob=0.5, eraser_prob=0.5)
    runs = [augment_images(images, np.random.default_rng(seed), opts) for seed in (11, 11, 12)]
    assert all(np.array_equal(a, b) for a, b in zip(runs[0], runs[1]))
    assert not all(np.array_equal(a, b) for a, b in zip(runs[0], runs[2]))
    for out in runs:
        assert all(o.dtype == np.uint8 and o.shape == shape for o in out)
    assert all(np.array_equal(a, b) for a, b in zip(images, copies))  # inputs untouched


def test_symmetric_jitter_same_params_for_all_four() -> None:
    base = random_images(np.random.default_rng(7), n=1)[0]
    images = [base.copy() for _ in range(4)]
    sym = AugmentOptions(asymmetric_prob=0.0, eraser_prob=0.0)
    for seed in range(5):
        out = augment_images(images, np.random.default_rng(seed), sym)
        assert not np.array_equal(out[0], base)
        assert all(np.array_equal(out[0], o) for o in out[1:])
        # ... and it is one jitter of the stacked picture, as the official code
        rng = np.random.default_rng(seed)
        rng.random()
        params = sample_jitter_params(rng, sym)
        np.testing.assert_array_equal(np.concatenate(out), color_jitter(np.concatenate(images), params))
    asym = AugmentOptions(asymmetric_prob=1.0, eraser_prob=0.0)
    out = photometric_augment(images, np.random.default_rng(0), asym)
    assert not np.array_equal(out[0], out[1])


@pytest.mark.parametrize("shape", [(96, 100, 3), (96, 100)])
def test_eraser_only_touches_cameras_2_and_4(shape: tuple[int, ...]) -> None:
    images = random_images(np.random.default_rng(8), shape=shape)
    opts = replace(NO_JITTER, eraser_prob=1.0)
    for seed in range(10):
        out = augment_images(images, np.random.default_rng(seed), opts)
        assert np.array_equal(out[0], images[0]) and np.array_equal(out[2], images[2])
        for i in (1, 3):
            changed = np.any(out[i] != images[i], axis=-1) if len(shape) == 3 else out[i] != images[i]
            assert changed.any()
            fill = images[i].reshape(shape[0] * shape[1], -1).mean(axis=0).astype(np.uint8)
            assert np.all(out[i][changed] == (fill if len(shape) == 3 else fill[0]))
            # bounds scaled from 50-100 px at 768x800 to 6-12 px here: at most 2 rectangles of 11 x 12
            assert changed.sum() <= 2 * 11 * 12
            assert out[i].dtype == np.uint8


def test_eraser_probability_respected() -> None:
    images = random_images(np.random.default_rng(9), shape=(30, 30, 3))
    never = erase_occlusions(images, np.random.default_rng(0), replace(NO_JITTER, eraser_prob=0.0))
    assert all(np.array_equal(a, b) for a, b in zip(never, images))
    hits = sum(
        any(not np.array_equal(a, b) for a, b in zip(erase_occlusions(images, np.random.default_rng(s)), images))
        for s in range(400)
    )
    assert 40 <= hits <= 130  # p = 0.2
