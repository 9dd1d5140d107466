"""Parity with the official RomniStereo: parameter counts, checkpoint format, and (optionally) outputs."""

from __future__ import annotations

import importlib
import os
import sys
import types
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from romnistereo.model import (
    CheckpointMismatchError,
    Interleaving,
    RomniStereo,
    build_model_from_checkpoint,
    load_official_weights,
    official_to_ours,
    ours_to_official,
    read_official_checkpoint,
)

# Official parameter counts (trainable parameters, as train.py's count_parameters) of the full model with
# the official defaults (grey input, num_downsample 1, corr 4 levels x radius 4), obtained once by
# instantiating module.network.ROmniStereo from HalleyJiang/RomniStereo (HEAD) for each C.
OFFICIAL_PARAMETER_COUNTS = {4: 283_530, 8: 345_422, 32: 932_486, 64: 2_290_470}


def hand_parameter_count(c: int) -> int:
    """Trainable parameters of the official layout, summed layer by layer (weights + biases + BN affine)."""
    conv = lambda cin, cout, k: cin * cout * k * k + cout  # noqa: E731
    bn = lambda ch: 2 * ch  # noqa: E731
    extractor = conv(1, c, 5) + bn(c) + 16 * (conv(c, c, 3) + bn(c)) + conv(c, c, 3)
    mlp = (2 * c + 4) * c + c + c * 1 + 1  # 2C+4 -> C -> 1, 1x1x1 convs
    generator = 2 * mlp
    state_conv = conv(c, 2 * c, 1) + bn(2 * c)
    corr_planes = 4 * (2 * 4 + 1)
    motion = conv(corr_planes, 64, 1) + conv(64, 64, 3) + conv(1, 64, 7) + conv(64, 64, 3) + conv(128, 127, 3)
    gru = 3 * conv(2 * c + c + 128, 2 * c, 3)
    depth_head = conv(2 * c, 128, 3) + conv(128, 1, 3)
    mask = conv(2 * c, 128, 3) + conv(128, 4 * 9, 1)
    return extractor + generator + state_conv + motion + gru + depth_head + mask


def count(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


@pytest.mark.parametrize("c", [4, 8, 32, 64])
def test_parameter_counts_equal_official(c: int) -> None:
    assert hand_parameter_count(c) == OFFICIAL_PARAMETER_COUNTS[c]
    assert count(RomniStereo(base_channel=c)) == OFFICIAL_PARAMETER_COUNTS[c]


def _fake_easydict_module() -> types.ModuleType:
    """A throwaway stand-in for the `easydict` package, pickling like the real EasyDict
    (a dict subclass whose items are mirrored in the instance __dict__)."""
    module = types.ModuleType("easydict")

    class EasyDict(dict):
        def __init__(self, **kwargs: object) -> None:
            super().__init__(**kwargs)
            for k, v in kwargs.items():
                object.__setattr__(self, k, v)

    EasyDict.__module__ = "easydict"
    EasyDict.__qualname__ = "EasyDict"
    module.EasyDict = EasyDict  # type: ignore[attr-defined]
    return module


NET_OPTS = dict(
    base_channel=4,
    use_rgb=False,
    encoder_downsample_twice=False,
    num_downsample=1,
    corr_levels=4,
    corr_radius=4,
    num_invdepth=16,
    mixed_precision=True,  # the paper's models were trained with --mixed_precision
    fix_bn=False,
)


def _randomise_bn(model: torch.nn.Module, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.rand(m.running_mean.shape, generator=g) - 0.5)
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)


def write_official_checkpoint(model: RomniStereo, path: Path, monkeypatch: pytest.MonkeyPatch, opts: dict) -> None:
    """Save like the official train.py: DataParallel keys and an EasyDict net_opts."""
    with monkeypatch.context() as m:
        fake = _fake_easydict_module()
        m.setitem(sys.modules, "easydict", fake)
        torch.save(
            {
                "net_state_dict": ours_to_official(model.state_dict()),
                "net_opts": fake.EasyDict(**opts),
                "epoch": 29,
                "epoch_loss": torch.tensor(1.5),
            },
            path,
        )


def test_checkpoint_round_trip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    model = RomniStereo(base_channel=4, num_invdepth=16, iters=3)
    with torch.no_grad():
        _randomise_bn(model, 1)
    model.eval()
    path = tmp_path / "romnistereo4.pth"
    write_official_checkpoint(model, path, monkeypatch, NET_OPTS)
    monkeypatch.setitem(sys.modules, "easydict", None)

    # The checkpoint really holds an EasyDict global: the plain safe loader refuses it.
    with pytest.raises(Exception, match="easydict"):
        torch.load(path, weights_only=True)

    state, opts = read_official_checkpoint(path)
    assert opts == NET_OPTS and type(opts) is dict
    assert "context.state_conv.conv.weight" in state and not any(k.startswith("module.") for k in state)
    loaded = build_model_from_checkpoint(path, iters=3).eval()
    assert loaded.base_channel == 4 and loaded.num_invdepth == 16 and loaded.mixed_precision
    assert loaded.volume_gen.grid_embedding and loaded.context.zero_beyond_last_plane
    imgs = torch.randn(1, 4, 1, 32, 40)
    grids = torch.rand(4, 4, 16, 8, 2) * 2 - 1
    with torch.no_grad():
        assert torch.equal(model(imgs, grids, test_mode=True), loaded(imgs, grids, test_mode=True))
    # Loading into an already configured model gives the same weights.
    other = RomniStereo(base_channel=4, num_invdepth=16)
    assert load_official_weights(other, path)["base_channel"] == 4
    assert all(torch.equal(a, b) for a, b in zip(other.state_dict().values(), model.state_dict().values()))


def test_key_mapping_is_official_layout() -> None:
    keys = list(ours_to_official(RomniStereo(base_channel=4).state_dict()))
    assert "module.state_conv.conv.weight" in keys and "module.state_conv.bn.running_var" in keys
    assert "module.volume_gen.reference_mapping.linear1.weight" in keys
    assert "module.update_block.mask.2.weight" in keys and "module.update_block.gru.convq.bias" in keys
    assert "module.encoder.layers.17.conv.weight" in keys and "module.encoder.layers.17.bn.weight" not in keys
    ours = RomniStereo(base_channel=4).state_dict()
    assert list(official_to_ours(ours_to_official(ours))) == list(ours)


def test_mismatched_checkpoint_names_keys(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "romnistereo4.pth"
    write_official_checkpoint(RomniStereo(base_channel=4, num_invdepth=16), path, monkeypatch, NET_OPTS)
    monkeypatch.setitem(sys.modules, "easydict", None)
    with pytest.raises(CheckpointMismatchError) as err:
        load_official_weights(RomniStereo(base_channel=8, num_invdepth=16), path)
    msg = str(err.value)
    assert str(path) in msg and "mis-shaped" in msg
    assert "encoder.layers.0.conv.weight: checkpoint (4, 1, 5, 5) vs model (8, 1, 5, 5)" in msg
    with pytest.raises(CheckpointMismatchError, match=r"unexpected keys.*volume_gen\.reference_mapping\.linear1"):
        load_official_weights(RomniStereo(base_channel=4, num_invdepth=16, volume_generator=Interleaving()), path)
    with pytest.raises(CheckpointMismatchError, match=r"unexpected keys.*context\.state_conv"):
        load_official_weights(RomniStereo(base_channel=4, num_invdepth=16, context="zero"), path)


def test_real_easydict_checkpoint_loads_without_easydict(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    easydict = pytest.importorskip("easydict", reason="the real easydict package is not installed")
    path = tmp_path / "real.pth"
    model = RomniStereo(base_channel=4, num_invdepth=16)
    torch.save({"net_state_dict": ours_to_official(model.state_dict()), "net_opts": easydict.EasyDict(NET_OPTS)}, path)
    monkeypatch.setitem(sys.modules, "easydict", None)
    assert read_official_checkpoint(path)[1] == NET_OPTS


# ---------------------------------------------------------------------------------------------------
# Optional: against the official network itself.


@pytest.fixture
def official_network(monkeypatch: pytest.MonkeyPatch) -> Iterator[type]:
    repo = os.environ.get("ROMNI_REFERENCE_REPO")
    if not repo:
        pytest.skip("set ROMNI_REFERENCE_REPO to a checkout of HalleyJiang/RomniStereo to compare with it")
    if not (Path(repo) / "module" / "network.py").is_file():
        pytest.skip(f"ROMNI_REFERENCE_REPO={repo} has no module/network.py")
    for dep in ("easydict", "scipy", "matplotlib", "yaml"):
        try:
            importlib.import_module(dep)
        except ImportError:
            pytest.skip(f"the official network needs {dep}, which is not importable")
    # The official code uses the top-level package names `module` and `utils`: import it in isolation.
    before = set(sys.modules)
    monkeypatch.syspath_prepend(repo)
    for name in ("module", "utils"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    try:
        network = importlib.import_module("module.network")
    except ImportError as err:
        pytest.skip(f"the official network does not import here: {err}")
    yield network.ROmniStereo
    for name in set(sys.modules) - before:
        if name.split(".")[0] in ("module", "utils"):
            del sys.modules[name]


SHARED = Path(__file__).resolve().parents[2] / "shared"
SUNNY_CONFIG = SHARED / "omnimvs_samples" / "sunny_single" / "config.yaml"


def comparison_grids(source: str, h: int, w: int, n: int) -> torch.Tensor:
    """Sweep grids [4, h, w, n, 2]: random-but-valid, or from the real Sunny calibration."""
    if source == "random":
        g = torch.Generator().manual_seed(3)
        grids = torch.rand(4, h, w, n, 2, generator=g) * 2.2 - 1.1
        grids[torch.rand(4, h, w, n, generator=g) < 0.2] = -2.0
        return grids.clamp(-2, 1)
    if not SUNNY_CONFIG.is_file():
        pytest.skip(f"{SUNNY_CONFIG} is absent (no ../shared beside the project)")
    try:
        from romnistereo.geometry.rig import load_rig
        from romnistereo.geometry.sweep import SweepSpec, build_sweep_grids
    except ImportError as err:
        pytest.skip(f"romnistereo.geometry cannot build sweep grids yet: {err}")
    spec = SweepSpec(equirect_size=(2 * h, 2 * w), num_invdepth=2 * n, num_downsample=1)
    return build_sweep_grids(load_rig(SUNNY_CONFIG), spec)


@pytest.mark.parametrize("grid_source", ["random", "calibration"])
def test_matches_official_network(official_network: type, grid_source: str) -> None:
    from easydict import EasyDict

    torch.manual_seed(0)
    n_full, h, w = 32, 8, 32
    opts = EasyDict({**NET_OPTS, "num_invdepth": n_full, "mixed_precision": False})
    official = official_network(opts)
    with torch.no_grad():
        _randomise_bn(official, 2)
        # Larger residual steps so the estimate leaves [0, n-1] and exercises the clamps and the
        # context lookup's edge (zeros at/after the last plane).
        official.update_block.depth_head.conv2.weight.mul_(100.0)
    official.eval()
    ours = RomniStereo(base_channel=4, num_invdepth=n_full, iters=12).eval()
    load_state = official_to_ours(official.state_dict())
    ours.load_state_dict(load_state, strict=True)

    imgs = torch.randn(1, 4, 1, 48, 64, generator=torch.Generator().manual_seed(4))
    grids = comparison_grids(grid_source, h, w, n_full // 2)
    assert grids.shape == (4, h, w, n_full // 2, 2)
    with torch.no_grad():
        expected = official([imgs[:, i] for i in range(4)], list(grids), 12, test_mode=True)
        got = ours(imgs, grids, 12, test_mode=True)
        expected_seq = official([imgs[:, i] for i in range(4)], list(grids), 12)
        raw = ours(imgs, grids, 12)
    diff = (got - expected).abs()
    print(f"official vs ours ({grid_source} grids), test mode: mean |diff| {diff.mean().item():.3g}, "
          f"max |diff| {diff.max().item():.3g}")
    assert diff.mean() <= 1e-4 and diff.max() <= 1e-2, (diff.mean().item(), diff.max().item())
    for a, b in zip(raw, expected_seq):
        d = (a - b).abs()
        assert d.mean() <= 1e-4 and d.max() <= 1e-2
    assert (raw[-1] < 0).any() and (raw[-1] > n_full - 1).any()
    # The estimate reached the last plane, where the official context lookup's quirk matters.
    clamped = RomniStereo(base_channel=4, num_invdepth=n_full, iters=12, zero_beyond_last_plane=False).eval()
    clamped.load_state_dict(load_state, strict=True)
    with torch.no_grad():
        assert (clamped(imgs, grids, 12, test_mode=True) - expected).abs().max() > 1e-2
