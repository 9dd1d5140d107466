"""The C kernels of romnistereo.accel.native: the build (cache, errors, fallback), the Winograd tile layouts and the
correlation lookup against their definitions."""

from __future__ import annotations

import os
import shutil
import time
import warnings
from pathlib import Path

import pytest
import torch

from romnistereo.accel import fastconv, native
from romnistereo.accel.native import build
from romnistereo.model.corr import CorrPyramid

needs_cc = pytest.mark.skipif(shutil.which(os.environ.get("CC") or "cc") is None, reason="no C compiler")


@pytest.fixture
def fresh_loader(monkeypatch: pytest.MonkeyPatch) -> None:
    """Forget the process's loaded kernels for one test (and put them back after it)."""
    monkeypatch.setattr(build, "_loaded", {})
    monkeypatch.setattr(build, "_failures", {})


@pytest.fixture
def no_compiler(fresh_loader: None, monkeypatch: pytest.MonkeyPatch) -> None:
    """A machine without a C compiler (for this test's fresh loader)."""
    monkeypatch.setattr(build, "default_compiler", lambda: "/nonexistent/cc")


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
    with pytest.warns(RuntimeWarning, match="using the reference path: no C compiler"):
        assert native.winograd_kernels() is None
    assert native.winograd_kernels() is None  # remembered: no second build or warning
    assert not native.winograd_available()
    torch.manual_seed(0)
    x, grad = torch.randn(1, 24, 14, 20), torch.randn(1, 24, 14, 20)
    exp = torch.ops.aten.convolution_backward(grad, x, torch.zeros(24, 24, 3, 3), None, [1, 1], [1, 1], [1, 1], False,
                                              [0, 0], 1, [False, True, False])[1]
    torch.testing.assert_close(fastconv.winograd_weight_grad(x, grad, (1, 1)), exp, rtol=1e-4, atol=1e-4)


def test_forget_loaded_builds_again(fresh_loader: None, monkeypatch: pytest.MonkeyPatch) -> None:
    builds = []

    def fail(name: str, *args: object, **kwargs: object) -> Path:
        builds.append(name)
        raise native.NativeBuildError("no C compiler 'cc' on PATH")

    monkeypatch.setattr(build, "build_library", fail)
    with pytest.warns(RuntimeWarning, match=r"\(corr\.c\)"):
        assert not native.corr_available()
    assert build.failure("corr") == "no C compiler 'cc' on PATH"
    native.forget_loaded()
    assert build.failure("corr") is None
    with pytest.warns(RuntimeWarning):
        assert not native.corr_available()
    assert builds == ["corr", "corr"]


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
    last (ragged) one; the operator's channels split over 3 threads (the raw kernels in two calls each)."""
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
        threads = torch.get_num_threads()
        torch.set_num_threads(3)
        try:
            u.fill_(float("nan"))
            v.fill_(float("nan"))
            native.winograd_tiles_(x, grad, pad, y0, rows, u, v)
        finally:
            torch.set_num_threads(threads)
        torch.testing.assert_close(u.double(), eu, rtol=1e-5, atol=1e-4)
        torch.testing.assert_close(v.double(), ev, rtol=1e-5, atol=1e-4)


def _pyramid_rows(corr: torch.Tensor, levels: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The lookup's inputs by their definition: flat [B, h, w, P] (each level of ``corr`` [B, h, w, n] average-pooled
    by 2^l along n, framed by a zero plane on either side), first / size [L] int64."""
    rows, first, size, start, level = [], [], [], 0, corr
    for lvl in range(levels):
        if lvl:
            level = level[..., : level.shape[-1] // 2 * 2].unflatten(-1, (-1, 2)).mean(-1)
        rows.append(torch.nn.functional.pad(level, (1, 1)))
        first.append(start + 1)
        size.append(level.shape[-1])
        start += level.shape[-1] + 2
    return torch.cat(rows, -1), torch.tensor(first), torch.tensor(size)


def _lookup_by_definition(flat: torch.Tensor, pos: torch.Tensor, first: torch.Tensor, size: torch.Tensor,
                          radius: int) -> torch.Tensor:
    """[B, L * (2r + 1), h, w]: level l sampled at pos / 2^l + k - r, linearly between the integer planes beside it,
    zero outside the level (float64, differentiable in flat)."""
    out = []
    for lvl, (f, n) in enumerate(zip(first.tolist(), size.tolist())):
        x = pos.double() * 0.5**lvl
        x0 = torch.floor(x)
        frac = x - x0
        for k in range(-radius, radius + 1):
            taps = [torch.clamp(x0 + k + j, -1, n).long() + f for j in (0, 1)]
            lo, hi = (torch.gather(flat, -1, t[..., None])[..., 0] for t in taps)
            out.append(lo + (hi - lo) * frac)
    return torch.stack(out, 1)


@needs_cc
@pytest.mark.parametrize("shape", [(2, 5, 7, 48), (1, 3, 50, 31), (3, 2, 45, 20)])
def test_corr_lookup_op_matches_its_definition(shape: tuple[int, int, int, int], fresh_loader: None) -> None:
    """Values and gradients of romni::corr_lookup(_backward) against the lookup's definition in float64, with
    estimates inside, beyond either end and huge (the model replaces NaN by -1e4); batch > 1 and pixel ranges
    split over threads (more pixels than one block of 64)."""
    assert native.corr_available()
    torch.manual_seed(0)
    b, h, w, n = shape
    flat, first, size = _pyramid_rows(torch.randn(*shape), 4)
    pos = torch.rand(b, h, w) * (n + 12) - 6
    pos[0, 0, :4] = torch.tensor([-1e4, 1e30, -1e30, 1e4])
    got = native.corr_lookup(flat, pos, first, size, 4)
    assert got.shape == (b, 36, h, w) and got.is_contiguous()
    leaf = flat.double().requires_grad_()
    exp = _lookup_by_definition(leaf, pos, first, size, 4)
    torch.testing.assert_close(got.double(), exp.detach(), rtol=1e-6, atol=1e-6)
    grad = torch.randn(b, 36, h, w)
    (exp_grad,) = torch.autograd.grad(exp, leaf, grad.double())
    buffer = torch.ones_like(flat)  # the gradient is added to it
    native.corr_lookup_backward_(buffer, grad, pos, first, size, 4)
    torch.testing.assert_close(buffer.double() - 1, exp_grad, rtol=1e-5, atol=1e-5)


def test_corr_pyramid_without_a_compiler_takes_the_torch_path(no_compiler: None) -> None:
    with pytest.warns(RuntimeWarning, match=r"\(corr\.c\).*reference path: no C compiler '/nonexistent/cc'"):
        assert not native.corr_available()
    pyramid = CorrPyramid.from_correlation(torch.randn(1, 2, 3, 16), 2, 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # where the pyramid itself asks for the kernels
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


def test_nnpack_outside_the_tested_torch_versions_is_unavailable(monkeypatch: pytest.MonkeyPatch) -> None:
    """NNPACK's private torch bindings are used only for the torch versions fastconv was tested with: elsewhere
    winograd_enabled() says False (one warning) and conv2d is torch's own conv."""
    assert fastconv._torch_version("2.13.0+cpu") == (2, 13)
    assert fastconv._torch_version("2.14.0a0+git1234") == (2, 14)
    assert fastconv._torch_version("unknown") == (0, 0)
    monkeypatch.setattr(fastconv, "NNPACK_TORCH_VERSIONS", ((1, 0), (1, 1)))
    monkeypatch.setitem(fastconv._state, "ready", None)
    with pytest.warns(RuntimeWarning, match=r"outside the versions .*\(>= 1\.0, < 1\.1\).*reference path"):
        assert not fastconv.winograd_enabled()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not fastconv.winograd_enabled()  # decided once
    torch.manual_seed(0)
    x, w = torch.randn(1, 16, 48, 64), torch.randn(64, 16, 3, 3)  # Winograd-sized
    assert not fastconv.would_use_winograd(x, w)
    assert torch.equal(fastconv.conv2d(x, w, None, 1), torch.nn.functional.conv2d(x, w, None, padding=1))
