"""Volume generators: four spherical feature volumes -> FoV-complete reference and target volumes.

Paper Sec. III-B. One interface (:class:`VolumeGenerator`), three interchangeable classes:

- :class:`Interleaving` (opposite interleaving of OmniMVS, no parameters),
- :class:`OppositeAdaptive` (the paper's opposite adaptive weighting, optionally with grid embedding;
  the official full model),
- :class:`AllWeighting` (softmax weighting of all four volumes).

Camera order everywhere is front, right, back, left (cam1..cam4).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

from romnistereo.accel import native
from romnistereo.model.sweep import NUM_CAMERAS, SweepTable

FRONT, RIGHT, BACK, LEFT = 0, 1, 2, 3


def grid_embedding_channels(grids: Tensor, camera: int, dtype: torch.dtype) -> Tensor:
    """The sweep grid of one camera as 2 channels: [4, h, w, n, 2] -> [1, 2, h*w*n] (x then y)."""
    grid = grids[camera]
    return grid.reshape(1, -1, 2).transpose(1, 2).to(dtype)


class PointwiseMLP(nn.Module):
    """Per-voxel two-layer MLP over channels: in -> hidden (ReLU) -> out (no output activation).

    The parameters are held in 1x1x1 ``nn.Conv3d`` modules named ``linear1``/``linear2`` (weights
    [out, in, 1, 1, 1]) so that the official state_dict loads; the forward pass is a matmul over channels,
    which is the same computation without Conv3d's cost. The input is given as a list of parts whose
    channel concatenation is the MLP input, so the big volumes are never concatenated (copied); parts
    with batch size 1 (the grid embedding) broadcast over the batch.
    """

    def __init__(self, in_channels: int, hidden_channels: int, out_channels: int) -> None:
        super().__init__()
        self.linear1 = nn.Conv3d(in_channels, hidden_channels, (1, 1, 1))
        self.linear2 = nn.Conv3d(hidden_channels, out_channels, (1, 1, 1))

    def forward(self, parts: list[Tensor]) -> Tensor:
        """parts: tensors [B or 1, c_i, L] with sum(c_i) = in_channels -> [B, out_channels, L]."""
        w1 = self.linear1.weight.flatten(1)
        hidden: Tensor | None = None
        start = 0
        for part in parts:
            stop = start + part.shape[1]
            term = torch.matmul(w1[:, start:stop], part)
            hidden = term if hidden is None else hidden + term
            start = stop
        if hidden is None or start != w1.shape[1]:
            raise ValueError(f"MLP expects {w1.shape[1]} input channels, got {start}")
        hidden = torch.relu(hidden + self.linear1.bias[:, None])
        return torch.matmul(self.linear2.weight.flatten(1), hidden) + self.linear2.bias[:, None]


class VolumeGenerator(nn.Module):
    """Interface: ``forward(volumes, grids) -> (reference, target)``.

    Args of ``forward``:
        volumes: the four spherical feature volumes [S_f, S_r, S_b, S_l], each [B, C, h, w, n].
        grids: the sweep grids [4, h, w, n, 2] (normalised fisheye coordinates, -2 outside the FoV).

    Returns:
        (reference [B, C, h, w, n], target [B, C, h, w, n]). The reference volume also serves as the
        context volume of the adaptive context.
    """

    #: Whether the fused form (:meth:`fisheye_table` + :meth:`combine`) is implemented; the model's fast path
    #: needs it, else it uses :meth:`forward`.
    supports_fused: bool = False

    def forward(self, volumes: list[Tensor], grids: Tensor) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    # -- fused form (see romnistereo.model.sweep: the sweep gathers rows of per-camera tables) -------------------

    def fisheye_tables(self, cam: int, features: Tensor, coords: Tensor) -> list[Tensor]:
        """Camera ``cam``'s tables for the gather: [rows, C] features -> a list of [rows, k_i] tables.

        The first C columns of the first table must be the features themselves. Other columns are per-row linear
        maps of the features and of ``coords`` ([rows, 2], each row's grid value, see ``SweepTable.coords``), which
        the bilinear gather then interpolates exactly like the features: e.g. the camera's share of an MLP's first
        layer. (One wide table gathers faster than several narrow ones: the gather's cost is mostly per row.)
        """
        return [features]

    def combine(self, gathered: list[list[Tensor]], columns: Tensor, width: int,
                reference_out: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Reference and target volumes from the four cameras' gathered tables.

        Args:
            gathered: per camera (front, right, back, left) its tables of :meth:`fisheye_tables` sampled at
                q rays x n spheres, each [q, n, k_i].
            columns: [q] long, the panorama column of each ray; width: the panorama width w.
            reference_out: optional [q, n, C] buffer the reference is written into (and returned as), which
                spares the caller a copy of it into its volume.

        Returns:
            (reference [q, n, C], target [q, n, C]), equal to :meth:`forward` at those points.
        """
        raise NotImplementedError

    def training_volumes(self, tables: list[list[Tensor]], sweep: SweepTable) -> tuple[Tensor, Tensor] | None:
        """Optional fused training form: the four cameras' :meth:`fisheye_tables` (which require grad) -> (reference
        [points, C], correlation <reference, target> / sqrt(C) [points]) for all ``sweep.points`` sphere points,
        differentiable; None where it does not apply (the caller then gathers and calls :meth:`combine`)."""
        return None


def split_columns(table: Tensor, sizes: list[int]) -> list[Tensor]:
    """The leading column groups of ``table`` [..., K] of widths ``sizes`` (any remaining columns are dropped).

    One ``split`` instead of several slices: the backward pass then concatenates the parts' gradients once,
    where each slice's backward would fill a zero tensor of the whole table and the sum add them (at paper size
    ~0.5 s of a training step at C = 4).
    """
    rest = table.shape[-1] - sum(sizes)
    if rest < 0:
        raise ValueError(f"a table of {table.shape[-1]} columns has no column groups {sizes}")
    parts = list(torch.split(table, [*sizes, rest], dim=-1))
    return parts[: len(sizes)]


def _store(out: Tensor | None, op: Callable[..., Tensor], *args: Tensor) -> Tensor:
    """``op(*args)``, written into ``out`` if given (with ``out=`` where the dtypes agree, else copied)."""
    if out is None:
        return op(*args)
    if out.dtype == torch.result_type(*args[-2:]):
        return op(*args, out=out)
    return out.copy_(op(*args))


#: Sphere points per chunk of the fused training pass (:class:`_OppositeVolumes`): its temporaries are four gathered
#: [points, 2C] tables and the blends' products (paper size, C = 4, forward + backward: 2^13 1.48 s, 2^15 0.87,
#: 2^17 0.70, 2^18 0.67, one chunk 0.72; per-chunk op overheads dominate below 2^16).
TRAIN_CHUNK_POINTS = 1 << 17


class _OppositeVolumes(torch.autograd.Function):
    """Training (float32): the four fisheye tables [rows_cam, 2C] ([S | P], see ``OppositeAdaptive.fisheye_tables``)
    -> the reference volume [points, C] and the correlation <reference, target> / sqrt(C) [points], gathered and
    blended in chunks of :data:`TRAIN_CHUNK_POINTS` points.

    A blend is sigmoid(w2 . relu(P_1 + P_2 + b1) + b2) * (S_1 - S_2) + S_2. Why one function instead of autograd
    through gathers and blends: the gathered tables ([points, 2C], 79 MB each at paper size, C = 4) are never
    stored, and neither are their gradients: the tables' gradients are sparse products of the sampling matrix
    with [points, C] gradients, one per column group. It keeps the two volumes and, per blend, S_1 - S_2, the
    ReLU output and the weight.
    """

    @staticmethod
    def forward(ctx, t_f: Tensor, t_r: Tensor, t_b: Tensor, t_l: Tensor,  # noqa: ANN001
                b1_ref: Tensor, w2_ref: Tensor, b2_ref: Tensor, b1_tgt: Tensor, w2_tgt: Tensor, b2_tgt: Tensor,
                sweep: SweepTable, c: int) -> tuple[Tensor, Tensor]:
        points = sweep.points
        new = t_f.new_empty
        ref, tgt, corr = new(points, c), new(points, c), new(points)
        saved = [(new(points, c), new(points, c), new(points)) for _ in range(2)]  # (diff, hidden, weight) per blend
        blends = ((FRONT, BACK, ref, b1_ref, w2_ref, b2_ref), (RIGHT, LEFT, tgt, b1_tgt, w2_tgt, b2_tgt))
        tables = (t_f, t_r, t_b, t_l)
        scale = t_f.new_full((c,), 1 / math.sqrt(c))
        for bound in sweep.chunk_bounds(TRAIN_CHUNK_POINTS):
            s, e = bound[0], bound[1]
            gathered = [sweep.gather(tables[cam], cam, s, e, sweep.chunk_entries(bound, cam))
                        for cam in range(NUM_CAMERAS)]
            for (cam1, cam2, out, b1, w2, b2), (diff, hidden, weight) in zip(blends, saved):
                first, second = gathered[cam1], gathered[cam2]
                h, wt, d = hidden[s:e], weight[s:e], diff[s:e]
                torch.add(first[:, c:], second[:, c:], out=h)
                h.add_(b1).relu_()
                torch.mv(h, w2, out=wt)
                wt.add_(b2).sigmoid_()
                torch.sub(first[:, :c], second[:, :c], out=d)
                torch.addcmul(second[:, :c], d, wt[:, None], out=out[s:e])
            torch.mv(ref[s:e] * tgt[s:e], scale, out=corr[s:e])
        ctx.sweep, ctx.c = sweep, c
        ctx.save_for_backward(ref, tgt, w2_ref, w2_tgt, *saved[0], *saved[1])
        ctx.set_materialize_grads(False)  # an unused output's gradient stays None instead of a zero volume
        return ref, corr

    @staticmethod
    def backward(ctx, g_ref: Tensor | None, g_corr: Tensor | None):  # noqa: ANN001, ANN205
        ref, tgt, w2_ref, w2_tgt, *saved = ctx.saved_tensors
        sweep, c = ctx.sweep, ctx.c
        bounds = [(b[0], b[1]) for b in sweep.chunk_bounds(TRAIN_CHUNK_POINTS)]
        inv = 1 / math.sqrt(c)

        def output_grad(k: int, s: int, e: int) -> Tensor | None:
            """The gradient of blend k's output (reference, target) at points s:e; d corr / d ref = tgt / sqrt(C),
            d corr / d tgt = ref / sqrt(C)."""
            own = g_ref[s:e] if k == 0 and g_ref is not None else None
            if g_corr is None:
                return own
            gc = g_corr[s:e, None] * inv
            other = (tgt, ref)[k][s:e]
            return gc * other if own is None else torch.addcmul(own, gc, other)

        # One blend at a time, in two full-size buffers: first (first camera's volume gradient G w, the hidden
        # layer's gradient), then the first buffer again for the second camera's G (1 - w). (Three buffers for
        # both blends at once were 236 MB at paper size, C = 4, on top of the backward pass's peak.) The second
        # blend reuses both: at 39 MB each they are above glibc's mmap threshold, and fresh ones cost ~10 k page
        # faults each (~25 ms).
        grads: list[Tensor | None] = [None] * NUM_CAMERAS
        params: list[Tensor] = []
        ones = ref.new_ones(c)
        kernels = _volume_kernels(ref, c)
        buffers: list[Tensor] = []
        g_ref = g_ref.contiguous() if g_ref is not None and kernels is not None else g_ref
        g_corr = g_corr.contiguous() if g_corr is not None and kernels is not None else g_corr
        for k, ((cam1, cam2), w2) in enumerate((((FRONT, BACK), w2_ref), ((RIGHT, LEFT), w2_tgt))):
            diff, hidden, weight = saved[3 * k : 3 * k + 3]
            g_b1, g_w2, g_b2 = torch.zeros_like(w2), torch.zeros_like(w2), w2.new_zeros(())
            if g_corr is None and (k == 1 or g_ref is None):  # this blend's output has no gradient
                params += [g_b1, g_w2, g_b2]
                continue
            if not buffers:
                buffers += [ref.new_empty(ref.shape), ref.new_empty(ref.shape)]
            g_vol, g_hid = buffers
            blend = (g_ref if k == 0 else None, g_corr, (tgt, ref)[k], diff, hidden, weight, w2.contiguous())
            if kernels is not None:
                sums = _blend_backward_native(kernels, blend, inv, False, g_vol, g_hid)
                g_b1.add_(sums[:c].float())
                g_w2.add_(sums[c : 2 * c].float())
                g_b2.add_(sums[2 * c].float())
            else:
                for s, e in bounds:
                    grad = output_grad(k, s, e)
                    d, h, wt = diff[s:e], hidden[s:e], weight[s:e]
                    # d out / d weight = diff; d weight / d logit = w (1 - w); the ReLU passes where hidden > 0.
                    g_logit = torch.mv(grad * d, ones).mul_(wt * (1 - wt))
                    # ReLU's own backward kernel (a masked_fill_ of hidden <= 0 runs ~20x slower).
                    gh = torch.ops.aten.threshold_backward.grad_input(g_logit[:, None] * w2, h, 0,
                                                                      grad_input=g_hid[s:e])
                    torch.mul(grad, wt[:, None], out=g_vol[s:e])
                    g_b1.add_(gh.sum(0))
                    g_w2.add_(torch.mv(h.t(), g_logit))
                    g_b2.add_(g_logit.sum())
            params += [g_b1, g_w2, g_b2]
            hid = [sweep.gather_transposed(g_hid, cam) if ctx.needs_input_grad[cam] else None for cam in (cam1, cam2)]
            if ctx.needs_input_grad[cam1]:
                grads[cam1] = torch.cat([sweep.gather_transposed(g_vol, cam1), hid[0]], 1)
            if ctx.needs_input_grad[cam2]:
                if kernels is not None:
                    _blend_backward_native(kernels, blend, inv, True, g_vol, None)
                else:
                    for s, e in bounds:
                        torch.sub(output_grad(k, s, e), g_vol[s:e], out=g_vol[s:e])  # G (1 - w) = G - G w
                grads[cam2] = torch.cat([sweep.gather_transposed(g_vol, cam2), hid[1]], 1)
        b1r, w2r, b2r, b1t, w2t, b2t = params
        return (*grads, b1r, w2r, b2r.reshape(1), b1t, w2t, b2t.reshape(1), None, None)


def _volume_kernels(ref: Tensor, c: int) -> native.VolumeKernels | None:
    """The fused blend backward where it applies (float32 on the CPU, at most its channel count)."""
    if ref.device.type != "cpu" or ref.dtype != torch.float32:
        return None
    kernels = native.volume_kernels()
    return kernels if kernels is not None and c <= kernels.max_channels else None


def _blend_backward_native(kernels: native.VolumeKernels, blend: tuple[Tensor | None, ...], inv: float,
                           second: bool, g_vol: Tensor, g_hid: Tensor | None) -> Tensor:
    """One blend's backward over all points by the C kernel (``volumes.c``): blend = (g_ref or None, g_corr or
    None, the other blend's output, diff, hidden, weight [points], w2 [C]), all contiguous. Writes g_vol (G w, or
    G (1 - w) with ``second``) and g_hid [points, C]; returns the float64 sums [2C + 1] (b1's, w2's and b2's
    gradients; zeros with ``second``)."""
    g_ref, g_corr, other, diff, hidden, weight, w2 = blend
    points, c = other.shape

    def ptr(t: Tensor | None) -> int | None:
        return None if t is None else t.data_ptr()

    def part(k: int, n: int) -> Tensor:
        sums = torch.zeros(2 * c + 1, dtype=torch.float64)  # this part's own partial sums
        kernels.blend_backward(ptr(g_ref), ptr(g_corr), other.data_ptr(), diff.data_ptr(), hidden.data_ptr(),
                               weight.data_ptr(), w2.data_ptr(), c, inv, *native.share(points, k, n), int(second),
                               g_vol.data_ptr(), ptr(g_hid), sums.data_ptr())
        return sums

    return torch.stack(native.run_parts(part, points)).sum(0)


def _check_volumes(volumes: list[Tensor]) -> None:
    if len(volumes) != NUM_CAMERAS:
        raise ValueError(f"expected {NUM_CAMERAS} spherical volumes, got {len(volumes)}")


class Interleaving(VolumeGenerator):
    """Opposite interleaving (OmniMVS): binary, depth-independent column masks; no parameters.

    reference = front volume on the middle half of the panorama's columns (w/4 <= col < 3w/4), back
    volume on the two outer quarters; target = left volume (cam4) on the left half (col < w/2), right
    volume (cam2) on the right half.

    Args:
        channels: accepted (and ignored) so that every generator is built by the same factory call.
    """

    def __init__(self, channels: int | None = None) -> None:
        super().__init__()
        self.channels = channels

    @staticmethod
    def masks(width: int, device: torch.device | None = None) -> tuple[Tensor, Tensor]:
        """Column masks for a panorama of ``width`` columns: (front_columns [w], right_columns [w]) bool.

        ``front_columns`` is True where the reference takes the front volume (else back);
        ``right_columns`` is True where the target takes the right volume (else left).
        """
        col = torch.arange(width, device=device)
        # Integer comparisons so that the halves/quarters are exact for any width.
        front = (4 * col >= width) & (4 * col < 3 * width)
        right = 2 * col >= width
        return front, right

    def forward(self, volumes: list[Tensor], grids: Tensor) -> tuple[Tensor, Tensor]:
        _check_volumes(volumes)
        s_f, s_r, s_b, s_l = volumes
        front, right = self.masks(s_f.shape[3], s_f.device)
        reference = torch.where(front[:, None], s_f, s_b)
        target = torch.where(right[:, None], s_r, s_l)
        return reference, target

    supports_fused = True

    def combine(self, gathered: list[list[Tensor]], columns: Tensor, width: int,
                reference_out: Tensor | None = None) -> tuple[Tensor, Tensor]:
        _check_volumes(gathered)
        c = gathered[0][0].shape[-1] if self.channels is None else self.channels
        s_f, s_r, s_b, s_l = (split_columns(g[0], [c])[0] for g in gathered)
        front, right = self.masks(width, s_f.device)
        reference = _store(reference_out, torch.where, front[columns][:, None, None], s_f, s_b)
        target = torch.where(right[columns][:, None, None], s_r, s_l)
        return reference, target


class OppositeAdaptive(VolumeGenerator):
    """Opposite adaptive weighting (paper Eq. 3), the official RomniStereo volume generator.

    W_f = sigmoid(MLP_ref([S_f, S_b (, G_f, G_b)])), S_ref = W_f * S_f + (1 - W_f) * S_b,
    W_r = sigmoid(MLP_tgt([S_r, S_l (, G_r, G_l)])), S_tgt = W_r * S_r + (1 - W_r) * S_l.
    MLPs: 2C (+4 with grid embedding) -> C -> 1. The input channel order is that of the official
    concatenation ``cat([S_f, S_b, G_f, G_b])`` (each grid as channels x, y).

    Args:
        channels: C, channels of the spherical volumes.
        grid_embedding: feed the sweep grids of the two cameras to the MLPs (paper's grid embedding).
    """

    def __init__(self, channels: int, grid_embedding: bool = True) -> None:
        super().__init__()
        self.channels = channels
        self.grid_embedding = grid_embedding
        in_channels = 2 * channels + (4 if grid_embedding else 0)
        self.reference_mapping = PointwiseMLP(in_channels, channels, 1)
        self.target_mapping = PointwiseMLP(in_channels, channels, 1)

    def _weight(self, mlp: PointwiseMLP, first: Tensor, second: Tensor, cams: tuple[int, int], grids: Tensor) -> Tensor:
        b, _, h, w, n = first.shape
        parts = [first.flatten(2), second.flatten(2)]
        if self.grid_embedding:
            parts += [grid_embedding_channels(grids, cam, first.dtype) for cam in cams]
        return torch.sigmoid(mlp(parts)).view(b, 1, h, w, n)

    def weights(self, volumes: list[Tensor], grids: Tensor) -> tuple[Tensor, Tensor]:
        """(W_f, W_r), each [B, 1, h, w, n] in (0, 1): the weights of the front and of the right volume."""
        _check_volumes(volumes)
        s_f, s_r, s_b, s_l = volumes
        w_f = self._weight(self.reference_mapping, s_f, s_b, (FRONT, BACK), grids)
        w_r = self._weight(self.target_mapping, s_r, s_l, (RIGHT, LEFT), grids)
        return w_f, w_r

    def forward(self, volumes: list[Tensor], grids: Tensor) -> tuple[Tensor, Tensor]:
        s_f, s_r, s_b, s_l = volumes
        w_f, w_r = self.weights(volumes, grids)
        # lerp(b, a, w) = w*a + (1-w)*b in one pass over the volume.
        reference = torch.lerp(s_b, s_f, w_f.to(s_f.dtype))
        target = torch.lerp(s_l, s_r, w_r.to(s_r.dtype))
        return reference, target

    # -- fused form ---------------------------------------------------------------------------------------------
    # Table of camera cam = [S_cam | P_cam] with P_cam = W1_cam S_cam + W1g_cam (G_cam + 2): the camera's block of
    # its MLP's first layer (the grid embedding shifted by +2, so that points outside the FoV, whose grid value
    # is (-2, -2) and whose bag is empty, read exactly their term 0; the bias absorbs the shift).

    supports_fused = True

    def _mlp_and_slot(self, cam: int) -> tuple[PointwiseMLP, int]:
        if cam in (FRONT, BACK):
            return self.reference_mapping, 0 if cam == FRONT else 1
        return self.target_mapping, 0 if cam == RIGHT else 1

    def fisheye_tables(self, cam: int, features: Tensor, coords: Tensor) -> list[Tensor]:
        mlp, slot = self._mlp_and_slot(cam)
        c = self.channels
        w1 = mlp.linear1.weight.flatten(1)
        proj = features @ w1[:, slot * c : (slot + 1) * c].t()
        if self.grid_embedding:
            g0 = 2 * c + 2 * slot
            proj = torch.addmm(proj, (coords + 2).to(proj.dtype), w1[:, g0 : g0 + 2].t())
        return [torch.cat([features, proj.to(features.dtype)], dim=-1)]

    def _fused_bias(self, mlp: PointwiseMLP) -> Tensor:
        bias = mlp.linear1.bias
        if self.grid_embedding:
            c = self.channels
            bias = bias - 2 * mlp.linear1.weight.flatten(1)[:, 2 * c :].sum(1)
        return bias

    def _blend(self, mlp: PointwiseMLP, first: list[Tensor], second: list[Tensor], out: Tensor | None = None) -> Tensor:
        c = self.channels
        w2 = mlp.linear2.weight.flatten(1)[0]
        first_table, second_table = first[0], second[0]
        (first_vol, first_proj), (second_vol, second_proj) = (split_columns(t, [c, c]) for t in (first_table,
                                                                                                 second_table))
        hidden = torch.add(first_proj, second_proj)
        hidden = hidden.add_(self._fused_bias(mlp).to(hidden.dtype)).relu_()
        logits = torch.matmul(hidden, w2.to(hidden.dtype)).add_(mlp.linear2.bias)
        # The blending weights are float32 whatever precision the tables are in.
        weight = torch.sigmoid(logits.float())[..., None]
        return _store(out, torch.lerp, second_vol, first_vol, weight.to(first_vol.dtype))

    def combine(self, gathered: list[list[Tensor]], columns: Tensor, width: int,
                reference_out: Tensor | None = None) -> tuple[Tensor, Tensor]:
        _check_volumes(gathered)
        s_f, s_r, s_b, s_l = gathered
        return (self._blend(self.reference_mapping, s_f, s_b, reference_out),
                self._blend(self.target_mapping, s_r, s_l))

    def training_volumes(self, tables: list[list[Tensor]], sweep: SweepTable) -> tuple[Tensor, Tensor] | None:
        if not (torch.is_grad_enabled() and all(t[0].dtype == torch.float32 for t in tables)) or \
                torch.is_autocast_enabled(tables[0][0].device.type):
            return None
        blend_params = []
        for mlp in (self.reference_mapping, self.target_mapping):
            blend_params += [self._fused_bias(mlp), mlp.linear2.weight.flatten(1)[0], mlp.linear2.bias]
        return _OppositeVolumes.apply(*(t[0] for t in tables), *blend_params, sweep, self.channels)


class AllWeighting(VolumeGenerator):
    """All-weighting: softmax weights over all four volumes, separately for reference and target.

    W_ref = softmax_cams(MLP_ref([S_f, S_r, S_b, S_l (, G_f, G_r, G_b, G_l)])), S_ref = sum_i W_ref,i S_i;
    likewise for the target with its own MLP. MLPs: 4C (+8 with grid embedding) -> C -> 4.

    Args:
        channels: C, channels of the spherical volumes.
        grid_embedding: also feed the four sweep grids to the MLPs.
    """

    def __init__(self, channels: int, grid_embedding: bool = False) -> None:
        super().__init__()
        self.channels = channels
        self.grid_embedding = grid_embedding
        in_channels = 4 * channels + (8 if grid_embedding else 0)
        self.reference_mapping = PointwiseMLP(in_channels, channels, NUM_CAMERAS)
        self.target_mapping = PointwiseMLP(in_channels, channels, NUM_CAMERAS)

    def weights(self, volumes: list[Tensor], grids: Tensor) -> tuple[Tensor, Tensor]:
        """(W_ref, W_tgt), each [B, 4, h, w, n], summing to 1 over the camera axis (dim 1)."""
        _check_volumes(volumes)
        b, _, h, w, n = volumes[0].shape
        parts = [v.flatten(2) for v in volumes]
        if self.grid_embedding:
            parts += [grid_embedding_channels(grids, cam, volumes[0].dtype) for cam in range(NUM_CAMERAS)]
        w_ref = torch.softmax(self.reference_mapping(parts), dim=1).view(b, NUM_CAMERAS, h, w, n)
        w_tgt = torch.softmax(self.target_mapping(parts), dim=1).view(b, NUM_CAMERAS, h, w, n)
        return w_ref, w_tgt

    @staticmethod
    def _combine(volumes: list[Tensor], weights: Tensor) -> Tensor:
        out = volumes[0] * weights[:, :1].to(volumes[0].dtype)
        for i in range(1, NUM_CAMERAS):
            out = torch.addcmul(out, volumes[i], weights[:, i : i + 1].to(volumes[i].dtype))
        return out

    def forward(self, volumes: list[Tensor], grids: Tensor) -> tuple[Tensor, Tensor]:
        w_ref, w_tgt = self.weights(volumes, grids)
        return self._combine(volumes, w_ref), self._combine(volumes, w_tgt)

    # -- fused form: table of camera cam = [S_cam | P_ref,cam | P_tgt,cam] (see OppositeAdaptive) --------------

    supports_fused = True

    def fisheye_tables(self, cam: int, features: Tensor, coords: Tensor) -> list[Tensor]:
        c = self.channels
        tables = [features]
        for mlp in (self.reference_mapping, self.target_mapping):
            w1 = mlp.linear1.weight.flatten(1)
            proj = features @ w1[:, cam * c : (cam + 1) * c].t()
            if self.grid_embedding:
                g0 = NUM_CAMERAS * c + 2 * cam
                proj = torch.addmm(proj, (coords + 2).to(proj.dtype), w1[:, g0 : g0 + 2].t())
            tables.append(proj.to(features.dtype))
        return [torch.cat(tables, dim=-1)]

    def _fused_bias(self, mlp: PointwiseMLP) -> Tensor:
        bias = mlp.linear1.bias
        if self.grid_embedding:
            bias = bias - 2 * mlp.linear1.weight.flatten(1)[:, NUM_CAMERAS * self.channels :].sum(1)
        return bias

    def combine(self, gathered: list[list[Tensor]], columns: Tensor, width: int,
                reference_out: Tensor | None = None) -> tuple[Tensor, Tensor]:
        _check_volumes(gathered)
        c = self.channels
        parts = [split_columns(g[0], [c, c, c]) for g in gathered]  # [S_cam, P_ref,cam, P_tgt,cam] per camera
        vols = [p[0] for p in parts]
        outs = []
        for k, mlp in enumerate((self.reference_mapping, self.target_mapping)):
            hidden = parts[0][1 + k] + parts[1][1 + k]
            hidden = hidden.add_(parts[2][1 + k]).add_(parts[3][1 + k])
            hidden = hidden.add_(self._fused_bias(mlp).to(hidden.dtype)).relu_()
            logits = torch.matmul(hidden, mlp.linear2.weight.flatten(1).t().to(hidden.dtype)).add_(mlp.linear2.bias)
            w = torch.softmax(logits.float(), dim=-1)
            out = _store(reference_out if k == 0 else None, torch.mul, vols[0], w[..., :1].to(vols[0].dtype))
            for i in range(1, NUM_CAMERAS):
                out = out.addcmul_(vols[i], w[..., i : i + 1].to(vols[i].dtype))
            outs.append(out)
        return outs[0], outs[1]
