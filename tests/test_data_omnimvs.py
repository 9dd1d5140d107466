"""The OmniMVS-layout dataset reader: real samples, a hand-built folder with GT, and bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from romnistereo.data.omnimvs import (
    OmniMVSDataset,
    OmniMVSOptions,
    binary_closing,
    crop_gt_rows,
    gt_to_index,
    infinite_holes,
)
from romnistereo.data.splits import UnknownDatasetError
from romnistereo.data.transforms import AugmentOptions, rgb_to_grey
from romnistereo.formats import DataFileError, read_image, write_image, write_invdepth
from romnistereo.geometry import ConfigError, InvDepthScale

from conftest import tiny_rig

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "omnimvs_samples"

# The tiny hand-made rig: 24x32 images, panorama 8x32 (GT stored over the full sphere: 16x32), N = 16.
IMG_SIZE = (24, 32)
EQUI = (8, 32)
N_INV = 16
MIN_DEPTH = 0.5
OPTS = OmniMVSOptions(equirect_size=EQUI, num_invdepth=N_INV)


def make_dataset(
    root: Path,
    frames: tuple[int, ...] = (1, 2, 3),
    rgb: bool = True,
    gt: bool = True,
    splits: dict | None = None,
    seed: int = 0,
) -> Path:
    """Write an OmniMVS-layout folder by hand: config.yaml, cam1..cam4 PNGs, omnidepth_gt_32 TIFFs (16x32)."""
    rng = np.random.default_rng(seed)
    doc = tiny_rig().to_config()
    doc["dataset"].update({"start": frames[0], "step": 1, "end": frames[-1]})
    if splits is not None:
        doc["synthetic"] = {"splits": splits}
    root.mkdir(parents=True, exist_ok=True)
    (root / "config.yaml").write_text(yaml.safe_dump(doc))
    shape = (*IMG_SIZE, 3) if rgb else IMG_SIZE
    for f in frames:
        for cam in range(1, 5):
            write_image(root / f"cam{cam}" / f"{f:05d}.png", rng.integers(0, 256, shape, dtype=np.uint8))
        if gt:
            inv = rng.uniform(0.05, 1.0 / MIN_DEPTH, (EQUI[1] // 2, EQUI[1])).astype(np.float32)
            write_invdepth(root / f"omnidepth_gt_{EQUI[1]}" / f"{f:05d}.tiff", inv)
    return root


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    return make_dataset(tmp_path / "tiny")


def assert_normalised(images: torch.Tensor, masks: np.ndarray) -> None:
    for cam in range(images.shape[0]):
        x = images[cam].numpy()
        inside, outside = x[:, ~masks[cam]], x[:, masks[cam]]
        assert np.all(outside == 0), f"camera {cam}: non-zero outside the FoV"
        for ch in range(x.shape[0]):
            assert abs(inside[ch].mean()) < 1e-4 and abs(inside[ch].std() - 1) < 1e-4


# ---------------------------------------------------------------------------------------------- real samples


def test_sunny_sample_rgb_read_as_truncated_grey() -> None:
    root = SHARED / "sunny_single"
    if not (root / "config.yaml").is_file():
        pytest.skip(f"real sample not available: {root} (needs ../shared/omnimvs_samples next to the repo)")
    ds = OmniMVSDataset(root, [1], OPTS)
    sample = ds[0]
    assert sample["images"].shape == (4, 1, 768, 800) and sample["images"].dtype == torch.float32
    assert sample["frame"] == 1 and sample["has_gt"] is False and not sample["valid"].any()
    assert_normalised(sample["images"], ds.invalid_masks)
    # the grey input is the truncated channel mean of the RGB file
    raw = read_image(root / "cam2" / "0001.png")
    grey = np.mean(raw.astype(np.float64), axis=2).astype(np.uint8)
    f = grey.astype(np.float32)
    inside = ~ds.invalid_masks[1]
    expected = (f[inside] - f[inside].mean()) / f[inside].std()
    np.testing.assert_allclose(sample["images"][1, 0].numpy()[inside], expected, atol=1e-4)


def test_itbt_sample_grey_frames() -> None:
    root = SHARED / "itbt_sample"
    if not (root / "config.yaml").is_file():
        pytest.skip(f"real sample not available: {root} (needs ../shared/omnimvs_samples next to the repo)")
    ds = OmniMVSDataset(root, "all", OPTS)
    assert ds.frames == (1, 2, 3)
    for i in range(3):
        sample = ds[i]
        assert sample["images"].shape == (4, 1, 1532, 1600)
        assert_normalised(sample["images"], ds.invalid_masks)


# ---------------------------------------------------------------------------------------------- hand-built folder


def test_tiny_sample_shapes_and_collate(tiny: Path) -> None:
    ds = OmniMVSDataset(tiny, [1, 2, 3], OmniMVSOptions(equirect_size=EQUI, num_invdepth=N_INV, use_rgb=True, return_raw=True))
    assert len(ds) == 3 and ds.name == "tiny" and ds.scale == InvDepthScale(N_INV, MIN_DEPTH)
    sample = ds[1]
    assert sample["images"].shape == (4, 3, *IMG_SIZE)
    assert sample["gt"].shape == EQUI and sample["gt"].dtype == torch.float32
    assert sample["valid"].shape == EQUI and sample["valid"].dtype == torch.bool
    assert sample["raw_images"].shape == (4, *IMG_SIZE, 3) and sample["raw_images"].dtype == torch.uint8
    assert sample["frame"] == 2 and sample["dataset"] == "tiny" and sample["has_gt"] is True
    assert_normalised(sample["images"], ds.invalid_masks)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    assert batch["images"].shape == (2, 4, 3, *IMG_SIZE) and batch["frame"].tolist() == [1, 2]


def test_gt_index_in_range_crop_and_hand_conversion(tiny: Path) -> None:
    ds = OmniMVSDataset(tiny, [1], OPTS)
    sample = ds[0]
    gt, valid = sample["gt"].numpy(), sample["valid"].numpy()
    assert valid.any()
    assert gt[valid].min() >= 0 and gt[valid].max() <= N_INV - 1
    # crop: rows round((16 - 8) / 2) = 4 .. 11 of the stored map; index by hand: (inv - 1/max_depth) / step
    from romnistereo.formats import read_invdepth

    full = read_invdepth(tiny / "omnidepth_gt_32" / "00001.tiff")
    step = (1 / MIN_DEPTH - ds.scale.min_invdepth) / (N_INV - 1)
    expected = (full[4:12].astype(np.float64) - ds.scale.min_invdepth) / step
    np.testing.assert_allclose(gt, expected, rtol=1e-6)
    assert gt[0, 0] == pytest.approx(full[4, 0] / (2.0 / 15.0), rel=1e-6)


def test_crop_offset_rounds_like_official() -> None:
    full = np.arange(9 * 2, dtype=np.float32).reshape(9, 2)
    assert crop_gt_rows(full, 4)[0, 0] == full[2, 0]  # round(2.5) = 2 (half to even, as the official)
    assert crop_gt_rows(full, 9) is full
    with pytest.raises(DataFileError, match="fewer than"):
        crop_gt_rows(full, 10, "gt.tiff")


def test_infinite_hole_rule_by_hand() -> None:
    inv = np.full((12, 14), 0.5, np.float32)
    far = 1e-4  # 10 km: "infinite" for the rule (< 1e-3 1/m) but a valid, positive index
    inv[:, 10:] = far  # a sky band: large infinite region touching the border
    inv[5, 4] = far  # a one-pixel infinite hole inside a surface -> removed (index -1)
    inv[0, 4] = far  # an infinite pixel on the border: the closing is 0 there (scipy border) -> kept
    inv[6, 12] = 0.0  # exactly 0 maps to (0 - 1/max_depth) / step < 0: invalid, as in the official loader
    scale = InvDepthScale(16, 0.5)
    index, valid = gt_to_index(inv, scale)
    assert index[5, 4] == -1 and not valid[5, 4]
    assert valid[0, 4] and index[0, 4] == pytest.approx(far / (2.0 / 15.0))
    assert valid[:, 10:].sum() == 12 * 4 - 1 and not valid[6, 12]  # the sky band is far, not noise
    assert index[3, 3] == pytest.approx(0.5 / (2.0 / 15.0))
    holes = infinite_holes(inv)
    assert holes.sum() == 1 and holes[5, 4]
    raw_index, raw_valid = gt_to_index(inv, scale, remove_noise=False)
    assert raw_valid[5, 4]


def test_valid_bound_is_n_like_official() -> None:
    scale = InvDepthScale(16, 0.5)
    inv = np.array([[scale.to_invdepth(16.0), scale.to_invdepth(16.5), -0.1]], np.float32)
    _, valid = gt_to_index(inv, scale, remove_noise=False)
    assert valid.tolist() == [[True, False, False]]


def test_closing_matches_scipy_border_behaviour() -> None:
    ndimage = pytest.importorskip("scipy.ndimage", reason="scipy (test-only) checks the closing's border handling")
    rng = np.random.default_rng(0)
    for _ in range(50):
        mask = rng.random((int(rng.integers(6, 30)), int(rng.integers(6, 30)))) < rng.uniform(0.3, 0.95)
        np.testing.assert_array_equal(binary_closing(mask, 5), ndimage.binary_closing(mask, np.ones((5, 5))))


def test_no_gt_is_nan_and_invalid(tmp_path: Path) -> None:
    root = make_dataset(tmp_path / "nogt", gt=False)
    sample = OmniMVSDataset(root, [2], OPTS)[0]
    assert sample["has_gt"] is False and torch.isnan(sample["gt"]).all() and not sample["valid"].any()
    with pytest.raises(DataFileError, match=r"omnidepth_gt_32/00001\.tiff"):
        OmniMVSDataset(root, [1, 2], OmniMVSOptions(equirect_size=EQUI, num_invdepth=N_INV, require_gt=True))


def test_mask_file_used_when_present_and_folder_never_written(tiny: Path) -> None:
    ds = OmniMVSDataset(tiny, [1], OPTS)
    computed = ds.invalid_masks.copy()
    assert not any(tiny.glob("mask*.png"))  # computed in memory, not written into the dataset
    custom = np.zeros(IMG_SIZE, np.uint8)
    custom[:, :8] = 255
    write_image(tiny / "mask3.png", custom)
    before = sorted(p.relative_to(tiny) for p in tiny.rglob("*"))
    ds = OmniMVSDataset(tiny, [1], OPTS)
    ds[0]
    assert np.array_equal(ds.invalid_masks[2], custom > 0)
    assert np.array_equal(ds.invalid_masks[0], computed[0])
    assert sorted(p.relative_to(tiny) for p in tiny.rglob("*")) == before
    assert_normalised(ds[0]["images"], ds.invalid_masks)


def test_augmented_samples_reproducible(tiny: Path) -> None:
    aug = AugmentOptions(asymmetric_prob=0.5, eraser_prob=1.0)

    def load(seed: int, epoch: int = 0) -> torch.Tensor:
        opts = OmniMVSOptions(equirect_size=EQUI, num_invdepth=N_INV, augment=True, augmentation=aug, seed=seed)
        ds = OmniMVSDataset(tiny, [1, 2], opts)
        ds.set_epoch(epoch)
        return ds[1]["images"]

    assert torch.equal(load(3), load(3))
    assert not torch.equal(load(3), load(4))
    assert not torch.equal(load(3), load(3, epoch=1))
    plain = OmniMVSDataset(tiny, [1, 2], OPTS)[1]["images"]
    assert not torch.equal(load(3), plain)


def test_grey_images_from_rgb_files(tiny: Path) -> None:
    ds = OmniMVSDataset(tiny, [3], OPTS)
    raw = read_image(tiny / "cam4" / "00003.png")
    f = rgb_to_grey(raw).astype(np.float32)
    inside = ~ds.invalid_masks[3]
    expected = (f[inside] - f[inside].mean()) / f[inside].std()
    np.testing.assert_allclose(ds[0]["images"][3, 0].numpy()[inside], expected, atol=1e-5)


def test_sweep_grids_cached_outside_dataset(tiny: Path, tmp_path: Path) -> None:
    ds = OmniMVSDataset(tiny, [1], OPTS)
    grids = ds.sweep_grids(tmp_path / "cache")
    assert tuple(grids.shape) == (4, 4, 16, 8, 2)
    assert any((tmp_path / "cache").rglob("*.npy")) and not any(tiny.rglob("*.npy"))


# ---------------------------------------------------------------------------------------------- splits


def test_synthetic_splits_from_config(tmp_path: Path) -> None:
    root = make_dataset(
        tmp_path / "synth", frames=tuple(range(1, 13)), gt=False, splits={"train": [[1, 10]], "test": [[11, 12]]}
    )
    opts = OmniMVSOptions(equirect_size=EQUI, num_invdepth=N_INV)
    train, val, test = (OmniMVSDataset(root, s, opts) for s in ("train", "val", "test"))
    assert test.frames == (11, 12) and val.frames == (10,) and train.frames == tuple(range(1, 10))
    assert OmniMVSDataset(root, "train_full", opts).frames == tuple(range(1, 11))
    assert OmniMVSDataset(root, "all", opts).frames == tuple(range(1, 13))


def test_real_split_by_folder_name(tmp_path: Path) -> None:
    root = make_dataset(tmp_path / "Sunny", frames=(1, 2), gt=False)
    with pytest.raises(DataFileError) as info:  # the folder is named like a real dataset but lacks most frames
        OmniMVSDataset(root, "test", OPTS)
    assert "00701.png" in str(info.value) and "300 requested" in str(info.value)


def test_unknown_dataset_split(tiny: Path) -> None:
    with pytest.raises(UnknownDatasetError, match="omnithings"):
        OmniMVSDataset(tiny, "train", OPTS)
    with pytest.raises(ValueError, match="unknown split"):
        OmniMVSDataset(tiny, "training", OPTS)


# ---------------------------------------------------------------------------------------------- bad input


def test_missing_root_and_config(tmp_path: Path) -> None:
    with pytest.raises(DataFileError, match="dataset folder not found"):
        OmniMVSDataset(tmp_path / "nowhere", [1], OPTS)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataFileError, match=r"empty/config\.yaml"):
        OmniMVSDataset(tmp_path / "empty", [1], OPTS)


def test_bad_config_names_key(tiny: Path) -> None:
    doc = yaml.safe_load((tiny / "config.yaml").read_text())
    del doc["dataset"]["img_fmt"]
    (tiny / "config.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match="dataset.img_fmt"):
        OmniMVSDataset(tiny, [1], OPTS)


def test_missing_camera_folder(tiny: Path) -> None:
    for p in (tiny / "cam3").iterdir():
        p.unlink()
    (tiny / "cam3").rmdir()
    with pytest.raises(DataFileError, match="camera folder.*cam3"):
        OmniMVSDataset(tiny, [1], OPTS)


def test_missing_frames_named(tiny: Path) -> None:
    (tiny / "cam2" / "00002.png").unlink()
    with pytest.raises(DataFileError) as info:
        OmniMVSDataset(tiny, [1, 2, 7], OPTS)
    msg = str(info.value)
    assert "cam2/00002.png" in msg and "frames 2, 7" in msg and "5 file(s) missing" in msg


def test_empty_frame_list(tiny: Path) -> None:
    with pytest.raises(ValueError, match="no frames"):
        OmniMVSDataset(tiny, [], OPTS)


def test_truncated_png_names_file(tiny: Path) -> None:
    path = tiny / "cam1" / "00002.png"
    path.write_bytes(path.read_bytes()[:40])
    ds = OmniMVSDataset(tiny, [1, 2], OPTS)  # existence is checked up front, decoding on read
    ds[0]
    with pytest.raises(DataFileError, match=r"cam1/00002\.png"):
        ds[1]


def test_image_size_mismatch_names_file(tiny: Path) -> None:
    write_image(tiny / "cam4" / "00001.png", np.zeros((20, 32, 3), np.uint8))
    with pytest.raises(DataFileError, match=r"cam4/00001\.png.*20x32.*24x32"):
        OmniMVSDataset(tiny, [1], OPTS)[0]


def test_gt_with_nan_names_file_and_count(tiny: Path) -> None:
    inv = np.full((16, 32), 0.5, np.float32)
    inv[0, :3] = np.nan
    inv[15, 0] = np.inf
    write_invdepth(tiny / "omnidepth_gt_32" / "00002.tiff", inv, thumbnail=np.zeros((8, 16, 3), np.uint8))
    ds = OmniMVSDataset(tiny, [2], OPTS)
    with pytest.raises(DataFileError, match=r"00002\.tiff.*4 non-finite.*3 NaN, 1 inf"):
        ds[0]


def test_gt_of_wrong_width(tiny: Path) -> None:
    with pytest.raises(DataFileError, match="omnidepth_gt_64"):
        OmniMVSDataset(tiny, [1], OmniMVSOptions(equirect_size=(16, 64), num_invdepth=N_INV, require_gt=True))
    write_invdepth(tiny / "omnidepth_gt_32" / "00001.tiff", np.ones((16, 30), np.float32))
    with pytest.raises(DataFileError, match="30 px wide"):
        OmniMVSDataset(tiny, [1], OPTS)[0]
