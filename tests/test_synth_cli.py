"""romni-synth's folder contract (what the official OmniMVS / RomniStereo loaders read), determinism, refusals, CLI."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
import yaml

from romnistereo.formats import read_image, read_invdepth
from romnistereo.geometry.rig import load_rig
from romnistereo.synth import GENERATOR_VERSION, OutputDirError, generate_dataset, load_calibration, split_frames
from romnistereo.synth.cli import main

GT_W = 64  # a reduced GT keeps these tests fast; the default is 256


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "things"
    generate_dataset("omnithings", out, frames=3, seed=4, gt_width=GT_W)
    return out


def test_layout_and_config_follow_the_omnimvs_contract(dataset):
    doc = yaml.safe_load((dataset / "config.yaml").read_text())
    assert doc["config"]["omnimvs_sweep_min_depth"] == 1.0
    ds = doc["dataset"]
    assert ds["img_fmt"] == "cam%d/%05d.png" and (ds["start"], ds["step"], ds["end"]) == (1, 1, 3)
    keys = {"poly", "inv_poly", "center", "affine", "image_size", "invalid_mask", "pose", "max_fov"}
    assert len(doc["cameras"]) == 4 and all(keys <= set(c) for c in doc["cameras"])
    meta = doc["synthetic"]
    assert meta["preset"] == "omnithings" and meta["seed"] == 4 and meta["frames"] == 3
    assert meta["scale"] == 0.25 and meta["gt_width"] == GT_W and meta["generator_version"] == GENERATOR_VERSION
    assert meta["splits"] == {"train": [[1, 2]], "test": [[3, 3]]} and meta["complete"] is True

    rig = load_rig(dataset)
    assert rig.cameras == load_calibration("urban").scaled(0.25).cameras
    assert rig.min_depth == 1.0
    for fidx in range(ds["start"], ds["end"] + ds["step"], ds["step"]):  # the official loader's frame loop
        for i, cam in enumerate(rig.cameras):
            img = read_image(dataset / (ds["img_fmt"] % (i + 1, fidx)), expected_size=cam.image_size)
            assert img.shape == (192, 200, 3) and img.dtype == np.uint8
            assert not img[~cam.fov_mask().numpy()].any()
        gt_path = dataset / ("omnidepth_gt_%d/%05d.tiff" % (GT_W, fidx))
        with tifffile.TiffFile(gt_path) as tif:
            pages = [p.asarray() for p in tif.pages]
        assert len(pages) == 2
        assert pages[0].dtype == np.uint8 and pages[0].shape == (GT_W // 4, GT_W // 2, 3)  # thumbnail first
        assert pages[1].dtype == np.float32 and pages[1].shape == (GT_W // 2, GT_W)  # full sphere, W/2 x W
        inv = read_invdepth(gt_path)
        assert np.array_equal(inv, pages[1]) and 0.0 <= inv.min() and inv.max() <= 1.0 / rig.min_depth
        # The official crop to the +-45 deg band: rows round((H_gt - H) / 2) .. + H.
        h = GT_W // 4
        sh = int(round((inv.shape[0] - h) / 2.0))
        assert inv[sh:sh + h].shape == (h, GT_W)
    for i, (cam, entry) in enumerate(zip(rig.cameras, doc["cameras"])):
        mask = cv2.imread(str(dataset / entry["invalid_mask"]), cv2.IMREAD_UNCHANGED)
        assert entry["invalid_mask"] == f"mask{i + 1}.png" and mask.dtype == np.uint8 and mask.ndim == 2
        assert set(np.unique(mask)) == {0, 255}
        assert np.array_equal(mask.astype(bool), cam.invalid_mask().numpy())  # what the official loader does


def test_splits():
    assert split_frames(1) == {"train": [[1, 1]], "test": []}
    assert split_frames(2) == {"train": [[1, 1]], "test": [[2, 2]]}
    assert split_frames(5) == {"train": [[1, 4]], "test": [[5, 5]]}
    assert split_frames(64) == {"train": [[1, 51]], "test": [[52, 64]]}
    with pytest.raises(ValueError):
        split_frames(0)


def test_deterministic_and_frame_independent(dataset, tmp_path):
    """Same arguments: byte-identical files; frame k does not depend on N or workers; another seed differs."""
    again = tmp_path / "again"
    generate_dataset("omnithings", again, frames=3, seed=4, gt_width=GT_W)
    assert _files(again) == _files(dataset)
    fewer = tmp_path / "fewer"
    generate_dataset("omnithings", fewer, frames=2, seed=4, gt_width=GT_W, workers=2)
    ref, got = _files(dataset), _files(fewer)
    frame_files = [k for k in got if k.endswith((".png", ".tiff")) and not k.startswith("mask")]
    assert len(frame_files) == 2 * 5
    assert all(got[k] == ref[k] for k in frame_files)
    other = tmp_path / "other"
    generate_dataset("omnithings", other, frames=1, seed=5, gt_width=GT_W)
    assert _files(other)["cam1/00001.png"] != ref["cam1/00001.png"]


def test_street_presets_differ_in_images_only(tmp_path):
    outs = {}
    for preset in ("sunny", "cloudy", "sunset"):
        outs[preset] = _files(generate_dataset(preset, tmp_path / preset, frames=1, seed=9, gt_width=GT_W).path)
        assert yaml.safe_load(outs[preset]["config.yaml"])["config"]["omnimvs_sweep_min_depth"] == 1.65
    gt = f"omnidepth_gt_{GT_W}/00001.tiff"
    assert outs["sunny"][gt] == outs["cloudy"][gt] == outs["sunset"][gt]
    for cam in range(1, 5):
        imgs = {p: outs[p][f"cam{cam}/00001.png"] for p in outs}
        assert len(set(imgs.values())) == 3


def test_refuses_foreign_and_existing_outputs(tmp_path, capsys):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    args = ["--preset", "omnihouse", "--frames", "2", "--gt-width", str(GT_W)]
    assert main([*args, "--out", str(foreign)]) == 2
    assert str(foreign) in capsys.readouterr().err
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]  # nothing written
    with pytest.raises(OutputDirError):
        generate_dataset("omnihouse", foreign, frames=1, gt_width=GT_W, overwrite=True)  # never into foreign files

    own = tmp_path / "own"
    assert main([*args, "--out", str(own)]) == 0
    assert main([*args, "--out", str(own)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(["--preset", "omnihouse", "--frames", "1", "--gt-width", str(GT_W), "--out", str(own),
                 "--overwrite"]) == 0
    assert sorted(p.name for p in (own / "cam1").iterdir()) == ["00001.png"]  # the old frames were replaced
    assert yaml.safe_load((own / "config.yaml").read_text())["dataset"]["end"] == 1

    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    assert main([*args, "--out", str(a_file)]) == 2


def test_cli_end_to_end_prints_a_summary(tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["--preset", "sunset", "--out", str(out), "--frames", "1", "--seed", "3", "--gt-width", "32"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert str(out) in line and "1 frames" in line and " s " in line
    assert (out / "omnidepth_gt_32" / "00001.tiff").is_file()
    with pytest.raises(SystemExit) as err:
        main(["--preset", "nope", "--out", str(tmp_path / "x"), "--frames", "1"])
    assert err.value.code == 2


def test_console_script(tmp_path):
    script = shutil.which("romni-synth") or str(Path(sys.executable).with_name("romni-synth"))
    if not os.access(script, os.X_OK):
        pytest.skip("the romni-synth console script is not installed")
    out = tmp_path / "script"
    run = subprocess.run([script, "--preset", "omnithings", "--out", str(out), "--frames", "1", "--gt-width", "32"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "romni-synth: wrote 1 frames" in run.stdout
    assert load_rig(out).cameras == load_calibration("urban").scaled(0.25).cameras
