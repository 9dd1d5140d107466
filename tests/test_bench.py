"""romni-bench and its harness (romnistereo.benchmarking): case names, stage timing from profiler ranges, the op
counter, the official network's ranges, the worker environment, and the JSON contract of tiny runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import nn
from torch.profiler import record_function

from romnistereo.accel.recompute import recompute_level
from romnistereo.apps.bench import main
from romnistereo.benchmarking.cases import UnknownCaseError, check_case, parse_case, write_weights
from romnistereo.benchmarking.instrument import (
    LABEL_STAGES,
    count_stage_ops,
    official_stage_labels,
    profile_stages,
    stage_of,
)
from romnistereo.benchmarking.worker import load_ours, worker_env

#: What every network case's entry has had (beside the ref_* / ratio / diff keys of --reference-repo runs and the
#: phases of training steps), and what the entry's machine description has.
ENTRY_KEYS = {"case", "size", "ours_times", "ours_s", "ours_min_s", "torch_threads", "precision", "weights",
              "case_wall_s", "machine", "command", "backend", "accelerations"}
MEMORY_KEYS = {"ours_peak_mb", "ours_rss_before_mb"}
MACHINE_KEYS = {"cpu", "cores", "torch", "torch_threads", "python", "cuda", "mkldnn_bf16", "capability",
                "omp_wait_policy"}
#: The official network's stages (as the harness has always named them).
OFFICIAL_STAGES = {"encoder", "sweep", "volume_gen", "corr_pyramid", "corr_lookup", "context", "update",
                   "update.motion_encoder", "update.gru", "update.heads", "upsample"}


def _known_stage(name: str) -> bool:
    return name in LABEL_STAGES.values() or name.startswith("kernel.") or name in ("backward", "optimizer")


def _bench(tmp_path: Path, *args: str, timeout: float = 600) -> dict[str, Any]:
    out = tmp_path / "bench.json"
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    env["ROMNI_CACHE_DIR"] = str(tmp_path / "cache")
    proc = subprocess.run([sys.executable, "-m", "romnistereo.apps.bench", "--size", "synthetic", *args,
                           "--cache-dir", str(tmp_path / "cache"), "--json", str(out)],
                          capture_output=True, text=True, env=env, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


# ---------------------------------------------------------------------------------------------------------------
# Cases


def test_case_names_select_kind_channels_precision_and_memory_mode() -> None:
    assert parse_case("infer_C32_bf16") == ("infer", 32, "bf16", "default")
    assert parse_case("train_step_C4") == ("train", 4, "fp32", "default")
    assert parse_case("train_step_C4_cheap") == ("train", 4, "fp32", "cheap")
    assert parse_case("train_step_C8_lowmem") == ("train", 8, "fp32", "lowmem")
    assert parse_case("train_step_C4_keepall") == ("train", 4, "fp32", "keepall")
    assert parse_case("train_step_C4_light") == ("train", 4, "fp32", "light")
    for aux in ("sweep_grid", "dataloader", "synth_render"):
        check_case(aux)
    for bad in ("infer_Cx", "infer_C4_bf17", "train_C4", "infer_C4_bf16_bf16", "train_step_C4_light_lowmem", ""):
        with pytest.raises(UnknownCaseError, match="unknown case"):
            check_case(bad)


def test_memory_modes_set_the_recompute_level(tmp_path: Path) -> None:
    weights = tmp_path / "w.pth"
    write_weights(str(weights), 4, 16, None, 0)
    levels = {m: recompute_level(load_ours(str(weights), "fp32", m)) for m in ("default", "light", "cheap", "keepall",
                                                                        "lowmem")}
    assert levels == {"default": "light", "light": "light", "cheap": "cheap", "keepall": "none", "lowmem": "all"}
    with pytest.raises(ValueError, match="memory mode"):
        load_ours(str(weights), "fp32", "tiny")


# ---------------------------------------------------------------------------------------------------------------
# Stage timing


def test_labels_map_to_the_stage_names_of_the_output() -> None:
    assert {label: stage_of(label) for label in LABEL_STAGES} == {
        "romni.encoder": "encoder", "romni.cost_volume": "sweep+volume_gen+corr", "romni.corr_lookup": "corr_lookup",
        "romni.context": "context", "romni.update": "update", "romni.update.motion_encoder": "update.motion_encoder",
        "romni.update.gru": "update.gru", "romni.update.heads": "update.heads", "romni.upsample": "upsample"}
    assert stage_of("romni::corr_lookup") == "kernel.corr_lookup"
    assert stage_of("aten::_nnpack_spatial_convolution") == "kernel.nnpack"
    assert stage_of("romni.sweep") == "sweep"
    assert stage_of("autograd::engine::evaluate_function: ConvolutionBackward0") == "backward"
    assert stage_of("Optimizer.step#AdamW.step") == "optimizer"
    for other in ("aten::conv2d", "romni.", "romnix.encoder", "bench.op:3"):
        assert stage_of(other) is None, other


class _Labelled(nn.Module):
    """A stand-in for the network: its stages in the network's ranges, one range nested in itself."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, 8, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with record_function("romni.encoder"):
            x = self.conv(x)
        with record_function("romni.update"):
            with record_function("romni.update"):  # e.g. a range entered again from a helper
                with record_function("romni.update.gru"):
                    time.sleep(0.03)
                    x = torch.tanh(x)
                with record_function("romni.update.heads"):
                    x = x * 2
                    if torch._nnpack_available():
                        x = torch._nnpack_spatial_convolution(x, torch.ones(8, 8, 3, 3), None, [1, 1])
        with record_function("romni.upsample"):
            return nn.functional.interpolate(x, scale_factor=2)


def test_stage_timer_reads_the_network_ranges() -> None:
    model = _Labelled()
    x = torch.randn(1, 3, 32, 32)
    seconds = profile_stages(lambda: model(x).sum().backward())
    expected = {"encoder", "update", "update.gru", "update.heads", "upsample", "backward"}
    if torch._nnpack_available():
        expected.add("kernel.nnpack")
    assert set(seconds) == expected
    assert all(v > 0 for v in seconds.values())
    # The nested range is inside the outer one: counted once, not twice.
    assert seconds["update.gru"] >= 0.03
    assert seconds["update"] >= seconds["update.gru"] + seconds["update.heads"]
    assert seconds["update"] < 1.5 * seconds["update.gru"] + seconds["update.heads"]


def test_op_counter_attributes_flops_and_bytes_to_the_ranges() -> None:
    model = _Labelled()
    x = torch.randn(1, 3, 32, 32)
    with torch.no_grad():
        flops, nbytes = count_stage_ops(lambda: model(x))
    assert flops["encoder"] == 2 * 8 * 32 * 32 * 3 * 9  # the 3 -> 8 3x3 conv
    assert nbytes["encoder"] >= 4 * (3 * 32 * 32 + 8 * 3 * 9 + 8 * 32 * 32)  # input, weight, output
    if torch._nnpack_available():
        nnpack = 2 * 8 * 32 * 32 * 8 * 9  # padding 1: 32x32 out
        assert flops["kernel.nnpack"] == nnpack and flops["update.heads"] == nnpack and flops["update"] == nnpack
    assert nbytes["update.gru"] > 0 and nbytes["upsample"] > 0


class _Corr:
    """Like the official correlation block: a plain class built in every forward, then called."""

    def __init__(self, volume: torch.Tensor) -> None:
        self.volume = volume * 1.0

    def __call__(self, index: torch.Tensor) -> torch.Tensor:
        return self.volume + index


class _OfficialLike(nn.Module):
    """The official network's layout (module and method names), nothing of its code."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder, self.volume_gen, self.state_conv = nn.Identity(), nn.Identity(), nn.Identity()
        self.update_block = nn.Module()
        for name in ("encoder", "gru", "depth_head", "mask"):
            setattr(self.update_block, name, nn.Identity())
        self.update_block.forward = lambda x: self.update_block.mask(self.update_block.depth_head(
            self.update_block.gru(self.update_block.encoder(x))))

    def spherical_sweep(self, x: torch.Tensor) -> torch.Tensor:
        return x + 1

    def volume_sample(self, x: torch.Tensor) -> torch.Tensor:
        return x * 2

    def upsample_invdepth_idx(self, x: torch.Tensor) -> torch.Tensor:
        return x - 1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        v = self.volume_gen(self.spherical_sweep(self.encoder(x)))
        corr = _Corr(v)
        net = self.state_conv(v)
        for _ in range(2):
            net = self.update_block(net + corr(self.volume_sample(v)))
        return self.upsample_invdepth_idx(net)


def test_official_network_gets_the_stage_ranges_from_outside_and_is_restored() -> None:
    net = _OfficialLike()
    update_forward = net.update_block.forward
    corr_methods = (vars(_Corr)["__init__"], vars(_Corr)["__call__"])
    x = torch.randn(2, 3)
    expected = net(x)
    with official_stage_labels(net, corr_block=_Corr):
        seconds = profile_stages(lambda: net(x))
        assert torch.equal(net(x), expected)
    assert set(seconds) == OFFICIAL_STAGES
    assert "forward" not in vars(net.encoder) and "spherical_sweep" not in vars(net)
    assert net.update_block.forward is update_forward
    assert (vars(_Corr)["__init__"], vars(_Corr)["__call__"]) == corr_methods


# ---------------------------------------------------------------------------------------------------------------
# Workers and the command line


def test_workers_sleep_openmp_unless_the_environment_chooses() -> None:
    assert worker_env({})["OMP_WAIT_POLICY"] == "PASSIVE"
    assert worker_env({"OMP_WAIT_POLICY": "ACTIVE"})["OMP_WAIT_POLICY"] == "ACTIVE"
    assert worker_env({"OMP_WAIT_POLICY": "ACTIVE"}, omp_passive=True)["OMP_WAIT_POLICY"] == "PASSIVE"
    assert worker_env({"PYTHONPATH": "/x"})["PYTHONPATH"].endswith(os.pathsep + "/x")


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="Linux's /proc")
def test_a_workers_peak_memory_is_its_own_not_its_parents() -> None:
    parent = torch.ones(64 << 20)  # 256 MB touched here, in the parent
    code = "from romnistereo.benchmarking.worker import _peak_rss_mb; print(_peak_rss_mb())"
    child = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert 0 < child < 200, child
    del parent


def test_an_unknown_case_fails_with_the_case_forms(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--cases", "infer_C4,infer_Cx"])
    assert exc.value.code != 0
    err = capsys.readouterr().err
    assert "unknown case 'infer_Cx'" in err and "train_step_C<c>" in err


def test_an_unknown_backend_fails_with_the_backends(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--cases", "infer_C4", "--backend", "bogus"])
    assert exc.value.code != 0
    err = capsys.readouterr().err
    assert "--backend 'bogus'" in err and "auto" in err and "reference" in err


def test_a_tiny_run_writes_the_json_contract(tmp_path: Path) -> None:
    data = _bench(tmp_path, "--cases", "infer_C4", "--repeats", "1", "--warmup", "0", "--stages")
    assert list(data) == ["infer_C4"]
    entry = data["infer_C4"]
    assert "error" not in entry, entry
    assert ENTRY_KEYS | MEMORY_KEYS <= set(entry), ENTRY_KEYS | MEMORY_KEYS - set(entry)
    assert MACHINE_KEYS <= set(entry["machine"])
    assert entry["machine"]["omp_wait_policy"] == "PASSIVE"
    assert entry["case"] == "infer_C4" and entry["size"] == "synthetic" and entry["precision"] == "fp32"
    assert entry["backend"] == "auto" and isinstance(entry["accelerations"], list)
    assert len(entry["ours_times"]) == 1 and entry["ours_s"] > 0 and entry["ours_peak_mb"] > 0
    assert entry["command"].startswith("romni-bench --size synthetic --cases infer_C4")
    # Stage times of whichever labelled stages the network has.
    seconds = entry["stages"]["ours"]["seconds"]
    assert all(_known_stage(k) and v >= 0 for k, v in seconds.items()), seconds


def test_both_backends_in_one_run(tmp_path: Path) -> None:
    data = _bench(tmp_path, "--cases", "sweep_grid,infer_C4", "--backend", "auto,reference", "--repeats", "1",
                  "--warmup", "0", "--iters", "1", "--no-memory")
    assert list(data) == ["sweep_grid", "infer_C4", "infer_C4@reference"]
    assert data["sweep_grid"]["ours_s"] > 0 and "backend" not in data["sweep_grid"]
    auto, ref = data["infer_C4"], data["infer_C4@reference"]
    assert "error" not in auto and "error" not in ref, (auto.get("error"), ref.get("error"))
    assert (auto["case"], auto["backend"]) == ("infer_C4", "auto")
    assert (ref["case"], ref["backend"], ref["accelerations"]) == ("infer_C4", "reference", [])
    assert ENTRY_KEYS <= set(ref) and ENTRY_KEYS <= set(auto)


def test_beside_the_official_network_without_warm_up(tmp_path: Path) -> None:
    """With --warmup 0 the first timed runs' outputs are compared; the official stages come from its ranges."""
    repo = os.environ.get("ROMNI_REFERENCE_REPO")
    if not repo or not (Path(repo) / "module" / "network.py").is_file():
        pytest.skip("set ROMNI_REFERENCE_REPO to a checkout of HalleyJiang/RomniStereo to compare with it")
    data = _bench(tmp_path, "--cases", "infer_C4", "--reference-repo", repo, "--repeats", "1", "--warmup", "0",
                  "--iters", "2", "--no-memory", "--stages")
    entry = data["infer_C4"]
    assert "error" not in entry, entry.get("error")
    assert entry["ratio"] > 0 and 0 <= entry["max_abs_diff"] < 1e-2
    assert {"ref_times", "ref_s", "ref_min_s", "mean_abs_diff", "compared"} <= set(entry)
    assert set(entry["stages"]["ref"]["seconds"]) == OFFICIAL_STAGES
