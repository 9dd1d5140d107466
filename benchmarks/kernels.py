"""The kernel measurements behind the model's fast paths (BENCHMARKS.md, "Kernel measurements").

    python benchmarks/kernels.py [--threads 1]

Prints, for this machine: conv rates of the update block's shapes (oneDNN NCHW / NHWC, NNPACK Winograd, bf16),
the single-output head conv and its 1x1 + shifted-sum form, weight-gradient rates (NCHW vs NHWC, batch 1 vs 12), the
Winograd weight gradient's tile products with the transforms in torch ops and in C (the operator
romni::winograd_tiles), the correlation lookup in torch ops and in C (romni::corr_lookup) and the operators'
per-call time on a tiny input against the bare ctypes kernel, the extractor's 32-channel conv (NCHW vs NHWC) and
its 4-channel conv (oneDNN vs C), the bilinear gather (grid_sample vs embedding_bag, by table width) and the copy
bandwidth. Minimum of several runs of process CPU time (robust on a shared machine); the per-call times are the
median wall time of many calls.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F

from romnistereo.accel import fastconv, native, smallconv
from romnistereo.accel.fastconv import single_output_conv2d
from romnistereo.model.corr import CorrPyramid


def best(fn, n: int = 5) -> float:  # noqa: ANN001
    fn()
    times = []
    for _ in range(n):
        start = time.process_time()
        fn()
        times.append(time.process_time() - start)
    return min(times)


def per_call(fn, calls: int = 2000) -> float:  # noqa: ANN001
    """Median wall time of one call over 7 runs of ``calls`` calls (s)."""
    for _ in range(calls // 10):
        fn()
    runs = []
    for _ in range(7):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        runs.append((time.perf_counter() - start) / calls)
    return statistics.median(runs)


def pyramid_rows(corr: torch.Tensor, levels: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The lookup operator's inputs for ``corr`` [B, h, w, n]: flat [B, h, w, P] (the levels, each framed by zero
    planes), first / size [L] int64."""
    rows, first, size, start, level = [], [], [], 0, corr
    for lvl in range(levels):
        if lvl:
            level = level[..., : level.shape[-1] // 2 * 2].unflatten(-1, (-1, 2)).mean(-1)
        rows.append(F.pad(level, (1, 1)))
        first.append(start + 1)
        size.append(level.shape[-1])
        start += level.shape[-1] + 2
    return torch.cat(rows, -1), torch.tensor(first), torch.tensor(size)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    nnpack = fastconv.winograd_enabled()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, capability "
          f"{torch.backends.cpu.get_cpu_capability()}, NNPACK {nnpack}, native bf16 "
          f"{torch.ops.mkldnn._is_mkldnn_bf16_supported()}")
    with torch.no_grad():
        print("\n3x3 convs at the update resolution (80x320), GFLOP/s of the direct algorithm's FLOPs:")
        for cin, cout in ((128, 127), (64, 64), (140, 24), (224, 64), (8, 128)):
            x = torch.randn(1, cin, 80, 320)
            w = torch.randn(cout, cin, 3, 3)
            fl = 2 * cin * cout * 9 * 80 * 320
            xc, wc = x.contiguous(memory_format=torch.channels_last), w.contiguous(memory_format=torch.channels_last)
            row = {"oneDNN NCHW": best(lambda: F.conv2d(x, w, padding=1)),
                   "oneDNN NHWC": best(lambda: F.conv2d(xc, wc, padding=1))}
            if nnpack:
                row["NNPACK Winograd"] = best(lambda: fastconv._nnpack(x, w, None, (1, 1)))
            if cin == 128:
                xb, wb = xc.bfloat16(), wc.bfloat16()
                row["bf16 NHWC"] = best(lambda: F.conv2d(xb, wb, padding=1), 2)
            print(f"  {cin:>3} -> {cout:<3}", ", ".join(f"{k} {fl / v / 1e9:.0f}" for k, v in row.items()))
        x = torch.randn(1, 128, 80, 320)
        w = torch.randn(1, 128, 3, 3)
        print("\nresidual head 128 -> 1 (3x3): oneDNN %.1f ms, 1x1 to 9 taps + shifted sum %.1f ms"
              % (1e3 * best(lambda: F.conv2d(x, w, padding=1)), 1e3 * best(lambda: single_output_conv2d(x, w, None,
                                                                                                        (1, 1)))))
        x = torch.randn(4, 32, 384, 400)
        w = torch.randn(32, 32, 3, 3)
        fl = 2 * 32 * 32 * 9 * 4 * 384 * 400
        xc, wc = x.contiguous(memory_format=torch.channels_last), w.contiguous(memory_format=torch.channels_last)
        print("extractor 32 -> 32 on 4 x 384x400: NCHW %.0f GFLOP/s, NHWC %.0f GFLOP/s"
              % (fl / best(lambda: F.conv2d(x, w, padding=1), 3) / 1e9,
                 fl / best(lambda: F.conv2d(xc, wc, padding=1), 3) / 1e9))
    # Batch 12 = the 12 recurrent iterations' weight gradients in one call (would deferring them pay?).
    print("\nweight gradients (GFLOP/s):")
    for cin, cout, hw, bs in ((128, 127, (80, 320), 1), (128, 127, (80, 320), 12), (32, 32, (384, 400), 4)):
        x = torch.randn(bs, cin, *hw)
        w = torch.randn(cout, cin, 3, 3)
        g = torch.randn(bs, cout, *hw)
        fl = 2 * cin * cout * 9 * hw[0] * hw[1] * bs
        res = []
        for a, b, c in ((x, w, g), tuple(t.contiguous(memory_format=torch.channels_last) for t in (x, w, g))):
            res.append(fl / best(lambda: torch.ops.aten.convolution_backward(
                c, a, b, None, [1, 1], [1, 1], [1, 1], False, [0, 0], 1, [False, True, False]), 3) / 1e9)
        print(f"  {cin} -> {cout} at {hw}, batch {bs}: NCHW {res[0]:.0f}, NHWC {res[1]:.0f}")
    print("\nWinograd weight gradient at 80x320 (ms; oneDNN / its tile products with the transforms in torch ops / "
          "in C):")
    for cin, cout in ((128, 127), (64, 64), (140, 24)):
        x, g = torch.randn(1, cin, 80, 320), torch.randn(1, cout, 80, 320)
        w = torch.zeros(cout, cin, 3, 3)
        a, bt, _ = fastconv._winograd_transforms(x.dtype, x.device)
        m = x.new_zeros(64, cout, cin)
        row = [best(lambda: torch.ops.aten.convolution_backward(g, x, w, None, [1, 1], [1, 1], [1, 1], False, [0, 0], 1,
                                                                [False, True, False]), 3),
               best(lambda: fastconv._tile_products_torch(x, g, (1, 1), a, bt, m), 3)]
        if native.winograd_available():
            row.append(best(lambda: fastconv._tile_products_native(x, g, (1, 1), m), 3))
        print(f"  {cin} -> {cout}: " + " / ".join(f"{1e3 * t:.1f}" for t in row))
    print("\ncorrelation lookup, 80x320 pixels, 4 levels of 96 planes, radius 4 (ms; torch ops / C):")
    with torch.no_grad():
        corr = torch.randn(1, 80, 320, 96)
        pyramid = CorrPyramid.from_correlation(corr, 4, 4)
        index = torch.rand(1, 1, 80, 320) * 96
        row = [best(lambda: pyramid(index), 5)]
        flat, first, size = pyramid_rows(corr, 4)
        if native.corr_available():
            row.append(best(lambda: native.corr_lookup(flat, index[:, 0], first, size, 4), 5))
        print("  " + " / ".join(f"{1e3 * t:.2f}" for t in row))
    if native.corr_available():
        # The operators' dispatch and checks against the bare kernel (the same C work): 1 x 4x8 pixels, 4 levels.
        flat, first, size = pyramid_rows(torch.randn(1, 4, 8, 16), 4)
        pos, grad, buffer = torch.rand(1, 4, 8) * 16, torch.randn(1, 36, 4, 8), torch.zeros_like(flat)
        out, kernels = torch.empty(1, 36, 4, 8), native.corr_kernels()
        bare = per_call(lambda: kernels.lookup(flat.data_ptr(), pos.data_ptr(), 1, 32, flat.shape[-1], 4,
                                               first.data_ptr(), size.data_ptr(), 4, 0, 32, out.data_ptr()))
        op = per_call(lambda: native.corr_lookup(flat, pos, first, size, 4))
        op_bwd = per_call(lambda: native.corr_lookup_backward_(buffer, grad, pos, first, size, 4))
        print(f"  per call on 1 x 4x8 pixels (us): bare ctypes kernel {1e6 * bare:.1f}, romni::corr_lookup "
              f"{1e6 * op:.1f}, romni::corr_lookup_backward {1e6 * op_bwd:.1f}")
    print("\nextractor 4 -> 4 3x3 on 4 x 384x400 channels-last (ms; oneDNN / C kernels, romnistereo.accel.smallconv):")
    if not native.smallconv_available():
        print("  no AVX2 + FMA build of the kernels here")
    else:
        x = torch.randn(4, 4, 384, 400).contiguous(memory_format=torch.channels_last).requires_grad_()
        w, b = torch.randn(4, 4, 3, 3, requires_grad=True), torch.randn(4, requires_grad=True)
        for d in (1, 4):
            with torch.no_grad():
                fwd = [best(lambda: F.conv2d(x, w, b, 1, d, d)), best(lambda: smallconv.conv3x3(x, w, b, d))]
            g = torch.randn(4, 4, 384, 400).contiguous(memory_format=torch.channels_last)
            bwd = []
            for out in (F.conv2d(x, w, b, 1, d, d), smallconv.conv3x3(x, w, b, d)):
                bwd.append(best(lambda: torch.autograd.grad(out, (x, w, b), g, retain_graph=True)))  # noqa: B023
            print(f"  dilation {d}: forward {1e3 * fwd[0]:.1f} / {1e3 * fwd[1]:.1f}, backward (input, weight and bias "
                  f"gradients) {1e3 * bwd[0]:.1f} / {1e3 * bwd[1]:.1f}")
    print("\nbilinear gather of 2.46 M sphere points from a 386x402 table (ns per point):")
    with torch.no_grad():
        P, rows = 80 * 320 * 96, 386 * 402
        grid = torch.rand(1, 1, P, 2) * 2 - 1
        for width in (4, 8, 12, 16, 32, 64):
            feats = torch.randn(1, width, 384, 400)
            table = torch.randn(rows, width)
            idx = torch.randint(0, rows - 403, (P // 4, 1), dtype=torch.int32) + torch.tensor([0, 1, 402, 403],
                                                                                                 dtype=torch.int32)
            wts = torch.rand(P // 4, 4)
            gs = best(lambda: F.grid_sample(feats, grid[:, :, : P // 4], align_corners=True), 3)
            eb = best(lambda: F.embedding_bag(idx, table, per_sample_weights=wts, mode="sum"), 3)
            print(f"  width {width:>2}: grid_sample {gs / (P // 4) * 1e9:.1f}, embedding_bag {eb / (P // 4) * 1e9:.1f}")
        big = torch.ones(64 << 20)
        print("\ncopy bandwidth: %.1f GB/s (read + write)" % (2 * big.numel() * 4 / best(lambda: big.clone(), 3) / 1e9))


if __name__ == "__main__":
    main()
