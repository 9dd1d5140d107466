"""``romni-predict``: the four files per frame on the real samples and a hand-made folder; sizes; refusals."""

from __future__ import annotations

import sys
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import tifffile
import torch
import yaml

from romnistereo.apps.predict import main
from romnistereo.formats import read_image, read_invdepth, write_image
from romnistereo.geometry import spherical_rays
from romnistereo.model import RomniStereo, save_official_checkpoint
from romnistereo.training.module import RomniStereoModule

from conftest import tiny_rig

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "omnimvs_samples"
SMALL = ("data.equirect_size=[32,128]", "data.num_invdepth=32", "model.iters=2")
# A tiny rig (the pattern of tests/test_data_omnimvs.py): 48x64 fisheyes, no GT.
IMG_SIZE = (48, 64)
TRAINED_EQUI = (16, 64)
NET_CFG = {
    "_target_": "romnistereo.model.RomniStereo",
    "base_channel": 4,
    "num_invdepth": 16,
    "iters": 2,
    "volume_generator": {"_target_": "romnistereo.model.OppositeAdaptive", "_partial_": True, "grid_embedding": True},
    "context": {"_target_": "romnistereo.model.AdaptiveContext", "_partial_": True},
}


def make_folder(root: Path, frames: tuple[int, ...] = (1, 2)) -> Path:
    """OmniMVS layout without GT: config.yaml (frames start..end) and cam1..cam4 RGB PNGs."""
    rig = tiny_rig(IMG_SIZE, 0.5)
    doc = rig.to_config()
    doc["dataset"].update({"start": frames[0], "step": 1, "end": frames[-1]})
    root.mkdir(parents=True)
    (root / "config.yaml").write_text(yaml.safe_dump(doc))
    rng = np.random.default_rng(0)
    for f in frames:
        for cam in range(1, 5):
            write_image(root / f"cam{cam}" / f"{f:05d}.png", rng.integers(0, 256, (*IMG_SIZE, 3), dtype=np.uint8))
    return root


def official_pth(path: Path) -> Path:
    """A random-weight official-layout checkpoint (net_opts num_invdepth 192, grey)."""
    torch.manual_seed(0)
    save_official_checkpoint(RomniStereo(base_channel=4, iters=2), path)
    return path


def lightning_ckpt(path: Path) -> Path:
    """Our layout by hand, trained (nominally) at 16x64, N = 16."""
    torch.manual_seed(0)
    module = RomniStereoModule(net=NET_CFG, eval_iters=2, data_spec={
        "equirect_size": list(TRAINED_EQUI), "num_invdepth": 16, "phi_deg": 45.0, "use_rgb": False})
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "pytorch-lightning_version": L.__version__}, path)
    return path


@pytest.fixture
def env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("ROMNI_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("ROMNI_RUNS_DIR", str(tmp_path / "runs"))
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    return tmp_path


def predict(monkeypatch: pytest.MonkeyPatch, *args: str) -> None:
    monkeypatch.setattr(sys, "argv", ["romni-predict", "device=cpu", *args])
    main()


def sample(name: str) -> Path:
    root = SHARED / name
    if not (root / "config.yaml").is_file():
        pytest.skip(f"real sample not available: {root} (needs ../shared/omnimvs_samples next to the repo)")
    return root


def read_ply(path: Path) -> np.ndarray:
    """Vertices of a binary little-endian PLY (float x, y, z; uchar red, green, blue), parsed by hand."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    assert [line for line in header if line.startswith("property")] == [
        "property float x", "property float y", "property float z",
        "property uchar red", "property uchar green", "property uchar blue"]
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    assert len(data) - end == count * dtype.itemsize
    return np.frombuffer(data[end:], dtype=dtype, count=count)


def check_frame(out: Path, frame: int, size: tuple[int, int], max_depth: float = 50.0) -> None:
    """The four files of one frame, with the contract's shapes and types, consistent with each other."""
    h, w = size
    tiff = out / f"{frame:05d}_invdepth.tiff"
    invdepth = read_invdepth(tiff)
    assert invdepth.shape == (h, w) and invdepth.dtype == np.float32 and np.isfinite(invdepth).all()
    with tifffile.TiffFile(tiff) as tif:  # the official two pages: uint8 thumbnail, float32 map
        assert [p.dtype for p in tif.pages] == [np.uint8, np.float32]
    for name in (f"{frame:05d}_invdepth.png", f"{frame:05d}_pano.png"):
        img = read_image(out / name)
        assert img.shape == (h, w, 3) and img.dtype == np.uint8, name
    vertex = read_ply(out / f"{frame:05d}.ply")
    keep = invdepth > 1.0 / max_depth
    assert len(vertex) == int(keep.sum())
    if len(vertex):
        points = np.stack([vertex["x"], vertex["y"], vertex["z"]], 1)
        expected = spherical_rays(h, w, 45.0).numpy()[keep] / invdepth[keep, None]
        np.testing.assert_allclose(points, expected, rtol=1e-4)
        pano = read_image(out / f"{frame:05d}_pano.png")
        np.testing.assert_array_equal(np.stack([vertex["red"], vertex["green"], vertex["blue"]], 1), pano[keep])


def test_predict_sunny_official_pth(env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root = sample("sunny_single")
    out = env / "out"
    predict(monkeypatch, f"ckpt_path={official_pth(env / 'official.pth')}", f"input_dir={root}", "frames=[1]",
            f"output_dir={out}", *SMALL)
    check_frame(out, 1, (32, 128))
    assert sorted(p.name for p in out.iterdir()) == ["00001.ply", "00001_invdepth.png", "00001_invdepth.tiff",
                                                      "00001_pano.png"]
    pano = read_image(out / "00001_pano.png")
    assert (pano.max(axis=2) > 0).mean() > 0.95  # the rig sees (nearly) all around: the panorama is textured


def test_predict_itbt_lightning_ckpt(env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Another calibration (1532x1600 grey, frames %05d) through its own config.yaml, two frames."""
    root = sample("itbt_sample")
    out = env / "out"
    predict(monkeypatch, f"ckpt_path={lightning_ckpt(env / 'model.ckpt')}", f"input_dir={root}", "frames=[1,2]",
            f"output_dir={out}", *SMALL)
    for frame in (1, 2):
        check_frame(out, frame, (32, 128))
    assert list((env / "cache" / "sweep_grids").glob("*.npy"))  # grids cached under paths.cache_dir


def test_predict_sizes_follow_the_checkpoint(env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No overrides: ours at its data_spec (16x64), official .pth at 160x640; frames default to start..end."""
    root = make_folder(env / "tiny", frames=(1, 2))
    out = env / "ours"
    predict(monkeypatch, f"ckpt_path={lightning_ckpt(env / 'model.ckpt')}", f"input_dir={root}",
            f"output_dir={out}", "max_depth=1e9")
    for frame in (1, 2):
        check_frame(out, frame, TRAINED_EQUI, max_depth=1e9)
    assert len(read_ply(out / "00001.ply")) == TRAINED_EQUI[0] * TRAINED_EQUI[1]  # every pixel within 1e9 m
    out = env / "official"
    predict(monkeypatch, f"ckpt_path={official_pth(env / 'official.pth')}", f"input_dir={root}", "frames=2",
            f"output_dir={out}", "model.iters=1")
    check_frame(out, 2, (160, 640))
    assert not (out / "00001_invdepth.tiff").exists()


def test_predict_reference_backend_writes_the_same_prediction(env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from romnistereo.formats import read_invdepth

    root = make_folder(env / "tiny", frames=(1,))
    ckpt = lightning_ckpt(env / "model.ckpt")
    for backend in ("auto", "reference"):
        predict(monkeypatch, f"ckpt_path={ckpt}", f"input_dir={root}", f"output_dir={env / backend}",
                f"model.backend={backend}")
    auto, reference = (read_invdepth(env / b / "00001_invdepth.tiff") for b in ("auto", "reference"))
    assert auto.shape == reference.shape == TRAINED_EQUI
    assert abs(auto - reference).max() <= 1e-3 * abs(reference).max()


def test_predict_missing_frames_named_before_anything(env: Path, monkeypatch: pytest.MonkeyPatch,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    root = make_folder(env / "tiny", frames=(1, 2))
    out = env / "out"
    # The checkpoint does not even exist: the frames are checked first, before any network is loaded or run.
    with pytest.raises(SystemExit) as exc:
        predict(monkeypatch, f"ckpt_path={env / 'absent.ckpt'}", f"input_dir={root}", "frames=[1,7,9]",
                f"output_dir={out}")
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "7, 9" in err and str(root) in err and "00007.png" in err
    assert not out.exists()
    with pytest.raises(SystemExit):
        predict(monkeypatch, f"ckpt_path={env / 'absent.ckpt'}", f"input_dir={root}", f"output_dir={out}")
    assert str(env / "absent.ckpt") in capsys.readouterr().err


def test_predict_refuses_to_overwrite(env: Path, monkeypatch: pytest.MonkeyPatch,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    root = make_folder(env / "tiny", frames=(1,))
    ckpt = lightning_ckpt(env / "model.ckpt")
    out = env / "out"
    args = (f"ckpt_path={ckpt}", f"input_dir={root}", f"output_dir={out}")
    out.mkdir()
    (out / "00001_pano.png").write_bytes(b"keep me")
    with pytest.raises(SystemExit) as exc:
        predict(monkeypatch, *args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert str(out / "00001_pano.png") in err and "overwrite=true" in err
    assert sorted(p.name for p in out.iterdir()) == ["00001_pano.png"]  # nothing else written either
    assert (out / "00001_pano.png").read_bytes() == b"keep me"
    predict(monkeypatch, *args, "overwrite=true")
    check_frame(out, 1, TRAINED_EQUI)


def test_predict_rgb_checkpoint_on_rgb_folder(env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An RGB network gets three-channel inputs (a grey pipeline would fail its first convolution)."""
    root = make_folder(env / "tiny", frames=(1,))
    torch.manual_seed(0)
    module = RomniStereoModule(net=NET_CFG | {"use_rgb": True}, eval_iters=1, data_spec={
        "equirect_size": list(TRAINED_EQUI), "num_invdepth": 16, "phi_deg": 45.0, "use_rgb": True})
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, env / "rgb.ckpt")
    out = env / "out"
    predict(monkeypatch, f"ckpt_path={env / 'rgb.ckpt'}", f"input_dir={root}", f"output_dir={out}")
    check_frame(out, 1, TRAINED_EQUI)
