"""benchmarks/bf16_accuracy.py's emulated bf16: products in fp32 from bf16 operands, rounded to bf16."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

import pytest
import torch
import torch.nn.functional as F

from conftest import load_benchmark


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    return load_benchmark("bf16_accuracy")


def test_bf16_conv_is_the_rounded_fp32_conv_of_the_bf16_operands(bench: ModuleType) -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 16, 12, 20, generator=g).bfloat16()
    w = torch.randn(8, 16, 3, 3, generator=g).bfloat16()
    b = torch.randn(8, generator=g).bfloat16()
    with bench.EmulatedBF16Products():
        out = F.conv2d(x, w, b, padding=1)
    assert out.dtype == torch.bfloat16
    expected = F.conv2d(x.float(), w.float(), b.float(), padding=1).bfloat16()
    assert torch.equal(out, expected)
    # The real bf16 kernel rounds at the same points, up to its summation order: within a couple of bf16 ulps.
    real = F.conv2d(x, w, b, padding=1).float()
    assert torch.allclose(out.float(), real, rtol=2 ** -6, atol=1e-2)


def test_bf16_matmul_emulated_and_fp32_untouched(bench: ModuleType) -> None:
    g = torch.Generator().manual_seed(1)
    a, m = torch.randn(5, 7, generator=g), torch.randn(7, 3, generator=g)
    with bench.EmulatedBF16Products():
        fp32 = a @ m
        bf16 = a.bfloat16() @ m.bfloat16()
    assert fp32.dtype == torch.float32 and torch.equal(fp32, a @ m)
    assert bf16.dtype == torch.bfloat16
    assert torch.equal(bf16, (a.bfloat16().float() @ m.bfloat16().float()).bfloat16())


def test_autocast_conv_under_emulation_matches_rounding(bench: ModuleType) -> None:
    conv = torch.nn.Conv2d(4, 6, 3, padding=1)
    x = torch.randn(1, 4, 8, 8, generator=torch.Generator().manual_seed(2))
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16), bench.EmulatedBF16Products():
        out = conv(x)
    expected = F.conv2d(x.bfloat16().float(), conv.weight.bfloat16().float(), conv.bias.bfloat16().float(),
                        padding=1).bfloat16()
    assert torch.equal(out, expected)


def test_run_folder_without_checkpoint_names_the_file(bench: ModuleType, tmp_path: Path) -> None:
    (tmp_path / "config.yaml").write_text("data: {}\n")
    with pytest.raises(SystemExit, match=r"last\.ckpt: not found; --run takes a romni-train run folder"):
        bench._load_run(tmp_path)
