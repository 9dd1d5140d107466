"""``romni-eval``: metrics.json over a hand-made OmniMVS folder with GT and over a data config's test sets."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
import yaml

from romnistereo.apps.eval import main
from romnistereo.data.datamodule import collate
from romnistereo.data.omnimvs import OmniMVSDataset, OmniMVSOptions
from romnistereo.formats import write_image, write_invdepth
from romnistereo.inference import load_for_inference
from romnistereo.metrics import OmniMVSMetrics
from romnistereo.model import RomniStereo, save_official_checkpoint
from romnistereo.training.module import RomniStereoModule

from conftest import tiny_rig

METRIC_KEYS = {">1", ">3", ">5", "MAE", "RMS"}
# The tiny rig of tests/test_data_omnimvs.py, at 48x64 fisheyes; panorama 16x64 (GT 32x64 full sphere), N = 16.
IMG_SIZE = (48, 64)
EQUI = (16, 64)
N_INV = 16
MIN_DEPTH = 0.5
NET_CFG = {
    "_target_": "romnistereo.model.RomniStereo",
    "base_channel": 4,
    "num_invdepth": N_INV,
    "iters": 2,
    "volume_generator": {"_target_": "romnistereo.model.OppositeAdaptive", "_partial_": True, "grid_embedding": True},
    "context": {"_target_": "romnistereo.model.AdaptiveContext", "_partial_": True},
}


def make_dataset(root: Path, frames: tuple[int, ...], gt_frames: tuple[int, ...], splits: dict | None = None) -> Path:
    """An OmniMVS-layout folder: config.yaml, cam1..cam4 grey PNGs, omnidepth_gt_64 TIFFs for ``gt_frames``."""
    rng = np.random.default_rng(0)
    doc = tiny_rig(IMG_SIZE, MIN_DEPTH).to_config()
    doc["dataset"].update({"start": frames[0], "step": 1, "end": frames[-1]})
    if splits is not None:
        doc["synthetic"] = {"splits": splits}
    root.mkdir(parents=True, exist_ok=True)
    (root / "config.yaml").write_text(yaml.safe_dump(doc))
    for f in frames:
        for cam in range(1, 5):
            write_image(root / f"cam{cam}" / f"{f:05d}.png", rng.integers(0, 256, IMG_SIZE, dtype=np.uint8))
    for f in gt_frames:
        inv = rng.uniform(0.05, 1.0 / MIN_DEPTH, (EQUI[1] // 2, EQUI[1])).astype(np.float32)
        write_invdepth(root / f"omnidepth_gt_{EQUI[1]}" / f"{f:05d}.tiff", inv)
    return root


def make_lightning_ckpt(path: Path) -> Path:
    """One of our checkpoints as Lightning writes it (``state_dict`` with ``net.*``; hyper-parameters with the net
    config and data_spec), of a random-weight tiny network."""
    torch.manual_seed(0)
    module = RomniStereoModule(net=NET_CFG, eval_iters=2, data_spec={
        "equirect_size": list(EQUI), "num_invdepth": N_INV, "phi_deg": 45.0, "use_rgb": False})
    trainer = L.Trainer(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=str(path.parent))
    trainer.strategy.connect(module)
    trainer.save_checkpoint(path)
    return path


@pytest.fixture
def env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("ROMNI_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("ROMNI_RUNS_DIR", str(tmp_path / "runs"))
    monkeypatch.setenv("ROMNI_DATA_ROOT", str(tmp_path / "data"))
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    return tmp_path


def romni_eval(monkeypatch: pytest.MonkeyPatch, *args: str) -> None:
    monkeypatch.setattr(sys, "argv", ["romni-eval", "device=cpu", *args])
    main()


def direct_metrics(ckpt: Path, root: Path, frames: list[int], cache: Path) -> dict[str, float]:
    """The metrics computed here, without the app: same network, same frames, OmniMVSMetrics."""
    net, spec = load_for_inference(ckpt, "cpu")
    ds = OmniMVSDataset(root, frames, OmniMVSOptions(equirect_size=EQUI, num_invdepth=N_INV, require_gt=True))
    grids = ds.sweep_grids(cache)
    metric = OmniMVSMetrics(N_INV)
    with torch.no_grad():
        for i in range(len(ds)):
            batch = collate([ds[i]])
            metric.update(net(batch["images"], grids, iters=2, test_mode=True)[:, 0], batch["gt"], batch["valid"])
    return {k: float(v) for k, v in metric.compute().items()}


def test_eval_folder_matches_direct_metrics(env: Path, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    root = make_dataset(env / "tiny_set", frames=(1, 2, 3), gt_frames=(1, 3))  # frame 2 has no GT: skipped
    ckpt = make_lightning_ckpt(env / "model.ckpt")
    out = env / "out"
    romni_eval(monkeypatch, f"ckpt_path={ckpt}", f"input_dir={root}", f"output_dir={out}")
    results = json.loads((out / "metrics.json").read_text())
    assert list(results) == ["tiny_set"] and set(results["tiny_set"]) == METRIC_KEYS
    assert all(math.isfinite(v) for v in results["tiny_set"].values())
    expected = direct_metrics(ckpt, root, [1, 3], env / "cache")
    for k in METRIC_KEYS:
        assert results["tiny_set"][k] == pytest.approx(expected[k], abs=1e-9), k
    printed = capsys.readouterr().out
    assert "tiny_set" in printed and f"{results['tiny_set']['MAE']:.2f}" in printed
    # nothing but output_dir and Hydra's own folder under the runs dir were written
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json"]
    assert (env / "runs" / "eval").is_dir()


def test_eval_backends_agree_and_a_wrong_one_names_the_key(env: Path, monkeypatch: pytest.MonkeyPatch,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    """model.backend=reference (the plain network) and =auto (accelerated) give the same metrics; a wrong value is
    refused with one line naming the key."""
    root = make_dataset(env / "tiny_set", frames=(1, 2), gt_frames=(1, 2))
    ckpt = make_lightning_ckpt(env / "model.ckpt")
    results = {}
    for backend in ("reference", "auto"):
        out = env / f"out_{backend}"
        romni_eval(monkeypatch, f"ckpt_path={ckpt}", f"input_dir={root}", f"output_dir={out}", f"model.backend={backend}")
        results[backend] = json.loads((out / "metrics.json").read_text())["tiny_set"]
    for k in METRIC_KEYS:
        assert results["auto"][k] == pytest.approx(results["reference"][k], abs=1e-3), k
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        romni_eval(monkeypatch, f"ckpt_path={ckpt}", f"input_dir={root}", f"output_dir={env / 'x'}", "model.backend=gpu")
    assert exc.value.code != 0
    assert "model.backend must be one of auto, reference" in capsys.readouterr().err


def test_eval_refuses_to_overwrite(env: Path, monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    root = make_dataset(env / "tiny", frames=(1,), gt_frames=(1,))
    ckpt = make_lightning_ckpt(env / "model.ckpt")
    out = env / "out"
    out.mkdir()
    (out / "metrics.json").write_text("{}")
    args = (f"ckpt_path={ckpt}", f"input_dir={root}", f"output_dir={out}")
    with pytest.raises(SystemExit) as exc:
        romni_eval(monkeypatch, *args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert str(out / "metrics.json") in err and "overwrite=true" in err
    assert (out / "metrics.json").read_text() == "{}"
    romni_eval(monkeypatch, *args, "overwrite=true")
    assert set(json.loads((out / "metrics.json").read_text())["tiny"]) == METRIC_KEYS


def test_eval_official_pth_with_size_overrides(env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An official .pth (trained at N=192) evaluated at the folder's 16x64, N=16 through data.* overrides."""
    root = make_dataset(env / "tiny", frames=(1, 2), gt_frames=(1, 2))
    torch.manual_seed(1)
    save_official_checkpoint(RomniStereo(base_channel=4, iters=2), env / "official.pth")
    out = env / "out"
    romni_eval(monkeypatch, f"ckpt_path={env / 'official.pth'}", f"input_dir={root}", f"output_dir={out}",
               f"data.equirect_size=[{EQUI[0]},{EQUI[1]}]", f"data.num_invdepth={N_INV}", "model.iters=2")
    values = json.loads((out / "metrics.json").read_text())["tiny"]
    assert set(values) == METRIC_KEYS and all(math.isfinite(v) for v in values.values())


def test_eval_data_config_test_sets(env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``data=omnithings``: the test split of each data.test_sets under paths.data_root (here: a tiny folder whose
    config.yaml lists its own splits), at the checkpoint's size."""
    make_dataset(env / "data" / "omnithings", frames=(1, 2, 3, 4), gt_frames=(1, 2, 3, 4),
                 splits={"train": [[1, 2]], "test": [[3, 4]]})
    ckpt = make_lightning_ckpt(env / "model.ckpt")
    out = env / "out"
    romni_eval(monkeypatch, f"ckpt_path={ckpt}", "data=omnithings", "data.test_sets=[omnithings]",
               f"output_dir={out}")
    results = json.loads((out / "metrics.json").read_text())
    assert list(results) == ["omnithings"] and set(results["omnithings"]) == METRIC_KEYS
    expected = direct_metrics(ckpt, env / "data" / "omnithings", [3, 4], env / "cache")
    assert results["omnithings"]["MAE"] == pytest.approx(expected["MAE"], abs=1e-9)


@pytest.mark.parametrize("case", ["no_gt", "no_ckpt", "no_folder"])
def test_eval_errors_name_the_path(env: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
                                   case: str) -> None:
    root = make_dataset(env / "nogt", frames=(1, 2), gt_frames=())
    ckpt = make_lightning_ckpt(env / "model.ckpt")
    missing = env / "missing"
    args = {
        "no_gt": (f"ckpt_path={ckpt}", f"input_dir={root}"),
        "no_ckpt": (f"ckpt_path={missing / 'x.ckpt'}", f"input_dir={root}"),
        "no_folder": (f"ckpt_path={ckpt}", f"input_dir={missing}"),
    }[case]
    with pytest.raises(SystemExit) as exc:
        romni_eval(monkeypatch, *args, f"output_dir={env / 'out'}")
    assert exc.value.code == 2
    err = capsys.readouterr().err
    named = {"no_gt": str(root), "no_ckpt": str(missing / "x.ckpt"), "no_folder": str(missing)}[case]
    assert named in err, err
    if case == "no_gt":
        assert "ground-truth" in err and "omnidepth_gt_64" in err
    assert not (env / "out" / "metrics.json").exists()


# ---------------------------------------------------------------------------------------------- the shared loader


def test_load_for_inference_specs_and_overrides(env: Path) -> None:
    ckpt = make_lightning_ckpt(env / "model.ckpt")
    net, spec = load_for_inference(ckpt, "cpu")
    assert (spec.equirect_size, spec.num_invdepth, spec.phi_deg, spec.use_rgb, spec.iters) == (EQUI, N_INV, 45.0,
                                                                                               False, 2)
    assert not net.training and next(net.parameters()).device.type == "cpu"
    # the weights are the checkpoint's
    saved = torch.load(ckpt, weights_only=True)["state_dict"]
    assert all(torch.equal(v, saved[f"net.{k}"]) for k, v in net.state_dict().items())
    # another N is allowed (the weights do not depend on it) but the output clamp follows it
    net, spec = load_for_inference(ckpt, "cpu", iters=3, equirect_size=[32, 128], num_invdepth=48)
    assert (spec.equirect_size, spec.num_invdepth, spec.iters) == ((32, 128), 48, 3) and net.num_invdepth == 48
    # a run folder resolves to its checkpoints/last.ckpt
    (env / "run" / "checkpoints").mkdir(parents=True)
    make_lightning_ckpt(env / "run" / "checkpoints" / "last.ckpt")
    assert load_for_inference(env / "run", "cpu")[1].equirect_size == EQUI


def test_load_for_inference_official_defaults(env: Path) -> None:
    torch.manual_seed(0)
    save_official_checkpoint(RomniStereo(base_channel=4, use_rgb=True, num_invdepth=64), env / "rgb.pth")
    net, spec = load_for_inference(env / "rgb.pth", "cpu")
    # official checkpoints record no panorama size: the paper's 160x640, phi 45; N and rgb from net_opts
    assert (spec.equirect_size, spec.num_invdepth, spec.phi_deg, spec.use_rgb) == ((160, 640), 64, 45.0, True)
    assert spec.source == "official" and net.num_invdepth == 64
    net, spec = load_for_inference(env / "rgb.pth", "cpu", num_invdepth=16)
    assert net.num_invdepth == 16 and spec.num_invdepth == 16
    (env / "junk.pth").write_text("not a checkpoint")
    with pytest.raises(Exception, match="junk.pth"):
        load_for_inference(env / "junk.pth", "cpu")
