"""The C kernels of romnistereo.accel.native: the build (cache, errors, fallback) and the Winograd tile layouts."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import pytest
import torch

from romnistereo.accel import fastconv, native
from romnistereo.model.corr import CorrPyramid
from romnistereo.accel.native import build

needs_cc = pytest.mark.skipif(shutil.which(os.environ.get("CC") or "cc") is None, reason="no C compiler")


@pytest.fixture
def fresh_loader(monkeypatch: pytest.MonkeyPatch) -> None:
    """Forget the process's loaded kernels for one test (and put them back after it)."""
    monkeypatch.setattr(build, "_loaded", {})
    monkeypatch.setitem(build._state, "enabled", True)


@needs_cc
def test_build_is_cached_by_source_flags_and_cpu(tmp_path: Path) -> None:
    first = native.build_library("winograd", tmp_path)
    assert first.parent == tmp_path / "native" and first.suffix == ".so"
    assert torch.backends.cpu.get_cpu_capability().lower() in first.name
    stamp = first.stat().st_mtime_ns
    assert native.build_library("winograd", tmp_path) == first and first.stat().st_mtime_ns == stamp  # reused
    assert [p.name for p in (tmp_path / "native").iterdir()] == [first.name]  # no temporary file left


def test_missing_compiler_is_named(tmp_path: Path) -> None:
    with pytest.raises(native.NativeBuildError, match=r"no C compiler '/nonexistent/cc'.*set CC"):
        native.build_library("winograd", tmp_path, compiler="/nonexistent/cc")


@needs_cc
def test_compiler_error_names_the_source_and_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    src = tmp_path / "src"
    src.mkdir()
    (src / "broken.c").write_text("int f(void) { return undefined_name; }\n")
    monkeypatch.setattr(build, "SOURCE_DIR", src)
    with pytest.raises(native.NativeBuildError, match=r"broken\.c.*undefined_name"):
        native.build_library("broken", tmp_path / "cache")
    assert list((tmp_path / "cache" / "native").iterdir()) == []


def test_unbuildable_kernels_warn_once_and_fall_back(fresh_loader: None, monkeypatch: pytest.MonkeyPatch) -> None:
    def fail(*args: object, **kwargs: object) -> Path:
        raise native.NativeBuildError("no C compiler 'cc' on PATH")

    monkeypatch.setattr(build, "build_library", fail)
    with pytest.warns(RuntimeWarning, match="slower torch path: no C compiler"):
        assert native.winograd_kernels() is None
    assert native.winograd_kernels() is None  # remembered: no second build or warning
    torch.manual_seed(0)
    x, grad = torch.randn(1, 24, 14, 20), torch.randn(1, 24, 14, 20)
    exp = torch.ops.aten.convolution_backward(grad, x, torch.zeros(24, 24, 3, 3), None, [1, 1], [1, 1], [1, 1], False,
                                              [0, 0], 1, [False, True, False])[1]
    torch.testing.assert_close(fastconv.winograd_weight_grad(x, grad, (1, 1)), exp, rtol=1e-4, atol=1e-4)


def test_switched_off_kernels_are_not_built(fresh_loader: None, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(build, "build_library", lambda *a, **k: pytest.fail("built although switched off"))
    native.set_native(False)
    assert not native.native_enabled() and native.winograd_kernels() is None


def _torch_tiles(x: torch.Tensor, grad: torch.Tensor, pad: tuple[int, int], y0: int, rows: int
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The transformed tiles by definition, in float64: u [64, O, T] = A dY A^T, v [64, I, T] = B^T X B for the
    6x6 output tiles of tile rows y0 .. y0 + rows (tile t = (b * rows + r) * tx + k, point i * 8 + j)."""
    a, bt, _ = fastconv._winograd_transforms(torch.float64, x.device)
    b, i, h, w = x.shape
    o, ho, wo = grad.shape[1:]
    tx = -(-wo // 6)
    gp = torch.zeros(b, o, 6 * (y0 + rows), 6 * tx, dtype=torch.float64)
    gp[:, :, : min(ho, 6 * (y0 + rows)), :wo] = grad[:, :, : 6 * (y0 + rows)].double()
    xp = torch.zeros(b, i, 6 * (y0 + rows) + 2 + h, 6 * tx + 2 + w, dtype=torch.float64)
    xp[:, :, pad[0] : pad[0] + h, pad[1] : pad[1] + w] = x.double()
    us, vs = [], []
    for bb in range(b):
        for r in range(y0, y0 + rows):
            for k in range(tx):
                d = gp[bb, :, 6 * r : 6 * r + 6, 6 * k : 6 * k + 6]
                us.append((a @ d @ a.t()).reshape(o, 64))
                t = xp[bb, :, 6 * r : 6 * r + 8, 6 * k : 6 * k + 8]
                vs.append((bt @ t @ bt.t()).reshape(i, 64))
    return torch.stack(us, -1).permute(1, 0, 2), torch.stack(vs, -1).permute(1, 0, 2)


@needs_cc
@pytest.mark.parametrize("pad", [(1, 1), (0, 2), (2, 0)])
def test_winograd_tiles_match_their_definition(pad: tuple[int, int], fresh_loader: None) -> None:
    """Batch 2, a map that is no multiple of the tiles, asymmetric padding, a band of tile rows in the middle and the
    last (ragged) one, the channels split in two calls."""
    kernels = native.winograd_kernels()
    assert kernels is not None
    torch.manual_seed(0)
    x = torch.randn(2, 5, 17, 23)
    ho, wo = 17 + 2 * pad[0] - 2, 23 + 2 * pad[1] - 2
    grad = torch.randn(2, 3, ho, wo)
    ty, tx = -(-ho // 6), -(-wo // 6)
    for y0, rows in ((1, 1), (ty - 2, 2)):
        tiles = 2 * rows * tx
        u = torch.full((64, 3, tiles), float("nan"))
        v = torch.full((64, 5, tiles), float("nan"))
        for lo, hi in ((0, 2), (2, 5)):
            assert kernels.input_tiles(x.data_ptr(), 2, 5, 17, 23, pad[0], pad[1], y0, rows, tx, lo, hi,
                                       v.data_ptr()) == 0
        for lo, hi in ((0, 1), (1, 3)):
            assert kernels.grad_tiles(grad.data_ptr(), 2, 3, ho, wo, y0, rows, tx, lo, hi, u.data_ptr()) == 0
        eu, ev = _torch_tiles(x, grad, pad, y0, rows)
        torch.testing.assert_close(u.double(), eu, rtol=1e-5, atol=1e-4)
        torch.testing.assert_close(v.double(), ev, rtol=1e-5, atol=1e-4)


@needs_cc
@pytest.mark.parametrize("shape", [(2, 5, 7, 48), (1, 3, 50, 31), (3, 2, 45, 20)])
def test_corr_lookup_kernel_matches_the_torch_lookup(shape: tuple[int, int, int, int], fresh_loader: None,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """Values and gradients of the C lookup against the torch gather, with estimates inside, beyond either end,
    NaN and huge; batch > 1 and pixel ranges split over threads (more pixels than one block of 64)."""
    assert native.corr_kernels() is not None
    torch.manual_seed(0)
    b, h, w, n = shape
    corr = torch.randn(*shape)
    index = torch.rand(b, 1, h, w) * (n + 12) - 6
    index[0, 0, 0, :4] = torch.tensor([float("nan"), 1e30, -1e30, float("inf")])
    grad = torch.randn(b, 36, h, w)
    results = []
    for on in (True, False):
        monkeypatch.setitem(build._state, "enabled", on)
        leaf = corr.clone().requires_grad_()
        pyramid = CorrPyramid.from_correlation(leaf, 4, 4)
        out = pyramid(index)
        assert out.shape == (b, 36, h, w) and out.is_contiguous()
        out.backward(grad)
        results.append((out.detach(), leaf.grad))
    (got, got_grad), (exp, exp_grad) = results
    torch.testing.assert_close(got, exp, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(got_grad, exp_grad, rtol=1e-6, atol=1e-5)


def test_corr_lookup_without_kernels_takes_the_torch_path(fresh_loader: None, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(build, "build_library", lambda *a, **k: pytest.fail("built although switched off"))
    native.set_native(False)
    pyramid = CorrPyramid.from_correlation(torch.randn(1, 2, 3, 16), 2, 1)
    assert pyramid._native_kernels(torch.zeros(1, 2, 3)) is None
    assert pyramid(torch.full((1, 1, 2, 3), 4.0)).shape == (1, 6, 2, 3)


@needs_cc
@pytest.mark.skipif(not hasattr(os, "fork"), reason="no fork on this platform")
def test_a_forked_child_starts_without_the_parents_thread_pools() -> None:
    """A DataLoader worker forked after the parent used the kernels' thread pool has none of its threads: it must
    not reuse the pool (its work would wait forever), and with its one torch thread it computes the same gradient."""
    torch.manual_seed(0)
    x, grad = torch.randn(1, 32, 12, 18), torch.randn(1, 32, 12, 18)
    exp = fastconv.winograd_weight_grad(x, grad, (1, 1))
    native.run_parts(lambda k, n: None, 2)  # the parent's pool of 2 now exists (on a 1-thread torch: of 1, unused)
    pid = os.fork()
    if pid == 0:  # the child: exit 0 only if it has no pools and computes the same gradient
        torch.set_num_threads(1)  # as a DataLoader worker does
        ok = native.thread_pool.cache_info().currsize == 0
        got = fastconv.winograd_weight_grad(x, grad, (1, 1))  # 1 thread: other GEMM rounding than the parent's
        ok = ok and bool((got - exp).abs().max() <= 1e-5 * exp.abs().max())
        os._exit(0 if ok else 1)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            assert os.waitstatus_to_exitcode(status) == 0
            return
        time.sleep(0.05)
    os.kill(pid, 9)
    os.waitpid(pid, 0)
    pytest.fail("the forked child hung")
