"""The fused cost volume (CPU): the spherical sweep, the volume generation and the correlation in one pass over
precomputed sweep tables (:mod:`romnistereo.accel.sweep_table`), so that neither the four spherical volumes nor the
target volume are ever stored.

Each built-in volume generator has a *fused form* here (:data:`FUSED_FORMS`, keyed by its exact class): the
generator's first MLP layer is applied per fisheye pixel (``fisheye_tables``) and gathered with the features, then
``combine`` finishes the MLP and the blend at the gathered points; opposite adaptive weighting also has a fused
training pass (:class:`_OppositeVolumes`). A generator without a fused form (any subclass too: it may compute
something else) takes the reference path of :class:`~romnistereo.model.cost_volume.CostVolume`, and so does a
generator whose submodules are not exactly those its form reads (``FusedForm.children``), or that carries hooks
(:func:`generator_refusal`).

:class:`FusedCostVolume` is a drop-in for :class:`~romnistereo.model.cost_volume.CostVolume`: same outputs up to
rounding, same gradients; its reference volume is channels-last in memory (a [B, h, w, n, C] tensor seen as
[B, C, h, w, n]), which :class:`~romnistereo.accel.context.FastAdaptiveContext` reads fast.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable

import torch
from torch import Tensor, nn

from romnistereo.accel import exact
from romnistereo.accel.corr import FastCorrPyramid
from romnistereo.accel.native import ops
from romnistereo.accel.sweep_table import SweepTable, sweep_gather
from romnistereo.model.cost_volume import CostVolume
from romnistereo.model.generators import (
    BACK,
    FRONT,
    LEFT,
    RIGHT,
    AllWeighting,
    Interleaving,
    OppositeAdaptive,
    PointwiseMLP,
    VolumeGenerator,
    check_volumes,
)
from romnistereo.model.sweep import NUM_CAMERAS

def split_columns(table: Tensor, sizes: list[int]) -> list[Tensor]:
    """The leading column groups of ``table`` [..., K] of widths ``sizes`` (any remaining columns are dropped).

    One ``split`` instead of several slices: the backward pass then concatenates the parts' gradients once,
    where each slice's backward would fill a zero tensor of the whole table and the sum add them (a visible part of
    a paper-size training step: BENCHMARKS.md, "Kernel measurements").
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


#: Sphere points per chunk of the fused training pass (:class:`_OppositeVolumes`): large enough that per-chunk op
#: overheads vanish, small enough that its temporaries stay small (BENCHMARKS.md, "Tuning constants of the
#: accelerations").
TRAIN_CHUNK_POINTS = 1 << 17


class _OppositeVolumes(torch.autograd.Function):
    """Training (float32): the four fisheye tables [rows_cam, 2C] ([S | P], see ``OppositeAdaptive.fisheye_tables``)
    -> the reference volume [points, C] and the correlation <reference, target> / sqrt(C) [points], gathered and
    blended in chunks of :data:`TRAIN_CHUNK_POINTS` points; the blend backward is a C kernel where it is built.

    A blend is sigmoid(w2 . relu(P_1 + P_2 + b1) + b2) * (S_1 - S_2) + S_2. Why one function instead of autograd
    through gathers and blends: the gathered tables ([points, 2C], as large as a volume each) are never stored, and neither are their gradients: the tables' gradients are sparse products of the sampling matrix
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
        # layer's gradient), then the first buffer again for the second camera's G (1 - w); three buffers for both
        # blends at once would add to the backward pass's peak. The second blend reuses both: buffers this large are
        # above glibc's mmap threshold, and fresh ones cost page faults.
        grads: list[Tensor | None] = [None] * NUM_CAMERAS
        params: list[Tensor] = []
        ones = ref.new_ones(c)
        native = ref.device.type == "cpu" and ref.dtype == torch.float32 and ops.blend_available(c)
        buffers: list[Tensor] = []
        g_ref = g_ref.contiguous() if g_ref is not None and native else g_ref
        g_corr = g_corr.contiguous() if g_corr is not None and native else g_corr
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
            if native:
                sums = ops.blend_backward(*blend, inv, False, g_vol, g_hid)
                g_b1.add_(sums[:c].float())
                g_w2.add_(sums[c : 2 * c].float())
                g_b2.add_(sums[2 * c].float())
            else:
                for s, e in bounds:
                    grad = output_grad(k, s, e)
                    d, h, wt = diff[s:e], hidden[s:e], weight[s:e]
                    # d out / d weight = diff; d weight / d logit = w (1 - w); the ReLU passes where hidden > 0.
                    g_logit = torch.mv(grad * d, ones).mul_(wt * (1 - wt))
                    # ReLU's own backward kernel (a masked_fill_ of hidden <= 0 runs many times slower:
                    # BENCHMARKS.md, "Kernel measurements").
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
                if native:
                    ops.blend_backward(*blend, inv, True, g_vol, None)
                else:
                    for s, e in bounds:
                        torch.sub(output_grad(k, s, e), g_vol[s:e], out=g_vol[s:e])  # G (1 - w) = G - G w
                grads[cam2] = torch.cat([sweep.gather_transposed(g_vol, cam2), hid[1]], 1)
        b1r, w2r, b2r, b1t, w2t, b2t = params
        return (*grads, b1r, w2r, b2r.reshape(1), b1t, w2t, b2t.reshape(1), None, None)




class FusedForm:
    """The fused form of one volume generator class (stateless; the generator is passed in).

    ``fisheye_tables(gen, cam, features, coords)``: camera ``cam``'s tables for the gather: [rows, C] features ->
    a list of [rows, k_i] tables. The first C columns of the first table are the features themselves; other columns
    are per-row linear maps of the features and of ``coords`` ([rows, 2], each row's grid value), which the bilinear
    gather interpolates exactly like the features (e.g. the camera's share of an MLP's first layer).

    ``combine(gen, gathered, columns, width, reference_out)``: the reference and target volumes [q, n, C] from the
    four cameras' gathered tables (each [q, n, k_i], q rays x n spheres); ``columns`` [q] long are the rays'
    panorama columns, ``width`` the panorama width; the reference is written into ``reference_out`` if given.

    ``training_volumes(gen, tables, sweep)``: optional fused training pass: the four cameras' tables (which require
    grad) -> (reference [points, C], correlation [points]), or None where it does not apply.

    ``children``: the exact types of the generator's submodules whose weights the form reads (every submodule
    must be one of them, see :func:`romnistereo.accel.exact.refusal`).
    """

    children: tuple[type[nn.Module], ...] = ()

    @staticmethod
    def fisheye_tables(gen: VolumeGenerator, cam: int, features: Tensor, coords: Tensor) -> list[Tensor]:
        return [features]

    @staticmethod
    def combine(gen: VolumeGenerator, gathered: list[list[Tensor]], columns: Tensor, width: int,
                reference_out: Tensor | None = None) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    @staticmethod
    def training_volumes(gen: VolumeGenerator, tables: list[list[Tensor]],
                         sweep: SweepTable) -> tuple[Tensor, Tensor] | None:
        return None


class InterleavingForm(FusedForm):
    """:class:`Interleaving`: the column masks applied to the gathered features."""

    @staticmethod
    def combine(gen: VolumeGenerator, gathered: list[list[Tensor]], columns: Tensor, width: int,
                reference_out: Tensor | None = None) -> tuple[Tensor, Tensor]:
        check_volumes(gathered, "cameras' tables")
        c = gathered[0][0].shape[-1] if gen.channels is None else gen.channels
        s_f, s_r, s_b, s_l = (split_columns(t[0], [c])[0] for t in gathered)
        front, right = Interleaving.masks(width, s_f.device)
        reference = _store(reference_out, torch.where, front[columns][:, None, None], s_f, s_b)
        target = torch.where(right[columns][:, None, None], s_r, s_l)
        return reference, target


# Opposite adaptive and all-weighting: the table of camera cam = [S_cam | P_cam] with P_cam = W1_cam S_cam +
# W1g_cam (G_cam + 2), the camera's block of its MLP's first layer (the grid embedding shifted by +2, so that points
# outside the FoV, whose grid value is (-2, -2) and whose bag is empty, read exactly their term 0; the bias absorbs
# the shift).


def _projection(features: Tensor, coords: Tensor, w1: Tensor, feature_block: int, grid_block: int | None,
                c: int) -> Tensor:
    proj = features @ w1[:, feature_block * c : (feature_block + 1) * c].t()
    if grid_block is not None:
        proj = torch.addmm(proj, (coords + 2).to(proj.dtype), w1[:, grid_block : grid_block + 2].t())
    return proj.to(features.dtype)


def _shifted_bias(mlp: PointwiseMLP, grid_embedding: bool, grid_start: int) -> Tensor:
    bias = mlp.linear1.bias
    if grid_embedding:
        bias = bias - 2 * mlp.linear1.weight.flatten(1)[:, grid_start:].sum(1)
    return bias


class OppositeAdaptiveForm(FusedForm):
    """:class:`OppositeAdaptive`: per camera [S | P], then each opposite pair's blend."""

    children = (PointwiseMLP, nn.Conv3d)

    @staticmethod
    def _mlp_and_slot(gen: OppositeAdaptive, cam: int) -> tuple[PointwiseMLP, int]:
        if cam in (FRONT, BACK):
            return gen.reference_mapping, 0 if cam == FRONT else 1
        return gen.target_mapping, 0 if cam == RIGHT else 1

    @staticmethod
    def fisheye_tables(gen: VolumeGenerator, cam: int, features: Tensor, coords: Tensor) -> list[Tensor]:
        mlp, slot = OppositeAdaptiveForm._mlp_and_slot(gen, cam)
        c = gen.channels
        grid = 2 * c + 2 * slot if gen.grid_embedding else None
        proj = _projection(features, coords, mlp.linear1.weight.flatten(1), slot, grid, c)
        return [torch.cat([features, proj], dim=-1)]

    @staticmethod
    def _bias(gen: OppositeAdaptive, mlp: PointwiseMLP) -> Tensor:
        return _shifted_bias(mlp, gen.grid_embedding, 2 * gen.channels)

    @staticmethod
    def _blend(gen: OppositeAdaptive, mlp: PointwiseMLP, first: list[Tensor], second: list[Tensor],
               out: Tensor | None = None) -> Tensor:
        c = gen.channels
        w2 = mlp.linear2.weight.flatten(1)[0]
        (first_vol, first_proj), (second_vol, second_proj) = (split_columns(t[0], [c, c]) for t in (first, second))
        hidden = torch.add(first_proj, second_proj)
        hidden = hidden.add_(OppositeAdaptiveForm._bias(gen, mlp).to(hidden.dtype)).relu_()
        logits = torch.matmul(hidden, w2.to(hidden.dtype)).add_(mlp.linear2.bias)
        # The blending weights are float32 whatever precision the tables are in.
        weight = torch.sigmoid(logits.float())[..., None]
        return _store(out, torch.lerp, second_vol, first_vol, weight.to(first_vol.dtype))

    @staticmethod
    def combine(gen: VolumeGenerator, gathered: list[list[Tensor]], columns: Tensor, width: int,
                reference_out: Tensor | None = None) -> tuple[Tensor, Tensor]:
        check_volumes(gathered, "cameras' tables")
        s_f, s_r, s_b, s_l = gathered
        return (OppositeAdaptiveForm._blend(gen, gen.reference_mapping, s_f, s_b, reference_out),
                OppositeAdaptiveForm._blend(gen, gen.target_mapping, s_r, s_l))

    @staticmethod
    def training_volumes(gen: VolumeGenerator, tables: list[list[Tensor]],
                         sweep: SweepTable) -> tuple[Tensor, Tensor] | None:
        if not (torch.is_grad_enabled() and all(t[0].dtype == torch.float32 for t in tables)) or \
                torch.is_autocast_enabled(tables[0][0].device.type):
            return None
        blend_params = []
        for mlp in (gen.reference_mapping, gen.target_mapping):
            blend_params += [OppositeAdaptiveForm._bias(gen, mlp), mlp.linear2.weight.flatten(1)[0], mlp.linear2.bias]
        return _OppositeVolumes.apply(*(t[0] for t in tables), *blend_params, sweep, gen.channels)


class AllWeightingForm(FusedForm):
    """:class:`AllWeighting`: per camera [S | P_ref | P_tgt], then the softmax over the four cameras."""

    children = (PointwiseMLP, nn.Conv3d)

    @staticmethod
    def fisheye_tables(gen: VolumeGenerator, cam: int, features: Tensor, coords: Tensor) -> list[Tensor]:
        c = gen.channels
        grid = NUM_CAMERAS * c + 2 * cam if gen.grid_embedding else None
        tables = [features]
        for mlp in (gen.reference_mapping, gen.target_mapping):
            tables.append(_projection(features, coords, mlp.linear1.weight.flatten(1), cam, grid, c))
        return [torch.cat(tables, dim=-1)]

    @staticmethod
    def combine(gen: VolumeGenerator, gathered: list[list[Tensor]], columns: Tensor, width: int,
                reference_out: Tensor | None = None) -> tuple[Tensor, Tensor]:
        check_volumes(gathered, "cameras' tables")
        c = gen.channels
        parts = [split_columns(t[0], [c, c, c]) for t in gathered]  # [S_cam, P_ref,cam, P_tgt,cam] per camera
        vols = [p[0] for p in parts]
        outs = []
        for k, mlp in enumerate((gen.reference_mapping, gen.target_mapping)):
            hidden = parts[0][1 + k] + parts[1][1 + k]
            hidden = hidden.add_(parts[2][1 + k]).add_(parts[3][1 + k])
            bias = _shifted_bias(mlp, gen.grid_embedding, NUM_CAMERAS * c)
            hidden = hidden.add_(bias.to(hidden.dtype)).relu_()
            logits = torch.matmul(hidden, mlp.linear2.weight.flatten(1).t().to(hidden.dtype)).add_(mlp.linear2.bias)
            w = torch.softmax(logits.float(), dim=-1)
            out = _store(reference_out if k == 0 else None, torch.mul, vols[0], w[..., :1].to(vols[0].dtype))
            for i in range(1, NUM_CAMERAS):
                out = out.addcmul_(vols[i], w[..., i : i + 1].to(vols[i].dtype))
            outs.append(out)
        return outs[0], outs[1]


#: The fused forms, keyed by the EXACT generator class (a subclass may compute something else: it gets none).
FUSED_FORMS: dict[type[VolumeGenerator], type[FusedForm]] = {
    Interleaving: InterleavingForm,
    OppositeAdaptive: OppositeAdaptiveForm,
    AllWeighting: AllWeightingForm,
}


def generator_refusal(generator: nn.Module, name: str = "the generator") -> str | None:
    """Why the fused cost volume must not compute ``generator`` (it takes the reference path), or None: its class has
    no fused form, a submodule is not exactly of a type its form reads, or it or a submodule carries hooks."""
    form = FUSED_FORMS.get(type(generator))
    if form is None:
        fused = ", ".join(sorted(g.__name__ for g in FUSED_FORMS))
        return f"{name} is a {exact.class_name(type(generator))}, which has no fused form (those of: {fused})"
    return exact.refusal(generator, form.children, itself=True, name=name)


#: Values (points x channels) per chunk of the fused inference pass: large enough that per-op overheads vanish,
#: small enough that the chunk temporaries stay a few MB (BENCHMARKS.md, "Tuning constants of the accelerations").
VOLUME_CHUNK_ELEMENTS = 1 << 19
#: ... but at least this many rays per chunk: each chunk costs ~25 small ops per camera (BENCHMARKS.md, "Tuning
#: constants of the accelerations").
VOLUME_CHUNK_MIN_RAYS = 512
#: Sweep tables kept per module (one per calibration / grid tensor).
MAX_SWEEP_TABLES = 4


def _tensor_version(t: Tensor) -> int | None:
    """The tensor's in-place version counter (a private torch attribute), None where this torch has none."""
    version = getattr(t, "_version", None)
    return version if isinstance(version, int) else None


def _pad_width(table: Tensor) -> Tensor:
    """Zero columns up to a width the gather kernel (fbgemm) runs fast: 8 or 16 for narrower tables (BENCHMARKS.md,
    "Tuning constants of the accelerations"). An 8-wide table (C = 4 with the adaptive generators) stays 8 wide."""
    width = table.shape[-1]
    target = 8 if width <= 8 else 16 if width <= 16 else width
    if target == width:
        return table
    return torch.nn.functional.pad(table, (0, target - width))


class FusedCostVolume(CostVolume):
    """:class:`CostVolume` as one pass over sweep tables for the generators of :data:`FUSED_FORMS` (CPU). Inference
    runs in chunks of whole rays and stores only the reference volume and the correlation; training runs whole
    volumes through autograd (the gather's backward is a sparse product), or the generator's fused training pass."""

    def _tables(self) -> OrderedDict:
        tables = self.__dict__.get("_sweep_tables")
        if tables is None:
            tables = self.__dict__["_sweep_tables"] = OrderedDict()
        return tables

    def clear_sweep_cache(self) -> None:
        """Forget the precomputed sweep tables (they are rebuilt on the next forward)."""
        self._tables().clear()

    def sweep_table(self, grids: Tensor, feature_size: tuple[int, int]) -> SweepTable:
        """The :class:`SweepTable` of ``grids`` for feature maps of ``feature_size``, cached.

        The cache holds the grid tensor itself (so its memory cannot be reused by another tensor while cached) and
        its version counter: an in-place change of the grids, or another grid tensor, builds a new table. Where torch
        has no version counter the grids' values are compared instead.
        """
        cache = self._tables()
        key = (grids.data_ptr(), tuple(grids.shape), tuple(grids.stride()), grids.dtype, grids.device,
               tuple(int(s) for s in feature_size))
        version = _tensor_version(grids)
        entry = cache.get(key)
        if entry is not None:
            same = entry[1] == version if version is not None else torch.equal(entry[0], grids)
            if same:
                cache.move_to_end(key)
                return entry[2]
        table = SweepTable(grids, feature_size)
        cache[key] = (grids if version is not None else grids.clone(), version, table)
        while len(cache) > MAX_SWEEP_TABLES:
            cache.popitem(last=False)
        return table

    def forward(self, features: Tensor, grids: Tensor, generator: VolumeGenerator) -> tuple[Tensor, Tensor]:
        # Checked at every call: the generator is passed in, not a submodule the registry checked.
        if generator_refusal(generator) is not None or min(features.shape[-2:]) < 2:
            return super().forward(features, grids, generator)
        form = FUSED_FORMS[type(generator)]
        if grids.dim() != 5 or grids.shape[0] != NUM_CAMERAS or grids.shape[-1] != 2:
            raise ValueError(f"grids must be [4, h, w, n, 2], got {tuple(grids.shape)}")
        device = features.device.type
        autocast = (torch.is_autocast_enabled(device), torch.get_autocast_dtype(device))
        features = features.float()
        with torch.autocast(device, enabled=False):
            return self._fused(form, generator, features, grids, lambda: torch.autocast(
                device, dtype=autocast[1], enabled=autocast[0]))

    def pyramid(self, corr: Tensor):  # noqa: ANN201 - a FastCorrPyramid
        return FastCorrPyramid.from_correlation(corr, num_levels=self.corr_levels, radius=self.corr_radius,
                                                native=ops.corr_available())

    def _fused(self, form: type[FusedForm], gen: VolumeGenerator, feats: Tensor, grids: Tensor,
               amp: Callable[[], torch.autocast]) -> tuple[Tensor, Tensor]:
        """Returns (reference [B, C, h, w, n] float32, channels-last in memory; correlation [B, h, w, n] float32)."""
        b, cams, c, hf, wf = feats.shape
        _, h, w, n, _ = grids.shape
        sweep = self.sweep_table(grids, (hf, wf))
        columns = torch.arange(h * w, device=feats.device) % w
        norm = math.sqrt(c)
        coords = [sweep.coords(cam) for cam in range(cams)]
        needs_grad = torch.is_grad_enabled() and (feats.requires_grad or any(p.requires_grad
                                                                             for p in gen.parameters()))
        if needs_grad:
            sweep.build_transposed()
            refs, corrs = [], []
            for bi in range(b):
                with amp():
                    tables = [form.fisheye_tables(gen, cam, sweep.feature_table(feats[bi, cam], cam), coords[cam])
                              for cam in range(cams)]
                    fused_pass = form.training_volumes(gen, tables, sweep)
                if fused_pass is not None:
                    refs.append(fused_pass[0])
                    corrs.append(fused_pass[1])
                    continue
                gathered = [[sweep_gather(t, sweep, cam).view(h * w, n, -1) for t in ts]
                            for cam, ts in enumerate(tables)]
                with amp():
                    ref, tgt = form.combine(gen, gathered, columns, w)
                ref, tgt = ref.float(), tgt.float()
                refs.append(ref)
                corrs.append(torch.linalg.vecdot(ref, tgt) / norm)
            # One sample: views, not a stacked copy.
            stack = (lambda ts: ts[0][None]) if b == 1 else torch.stack
            reference, corr = stack(refs).view(b, h, w, n, c), stack(corrs).view(b, h, w, n)
            return reference.permute(0, 4, 1, 2, 3), corr

        # Inference: fused in chunks of whole rays; only the reference volume and the correlation are stored.
        reference = feats.new_empty(b, h * w, n, c)
        corr = feats.new_empty(b, h * w, n)
        ones = feats.new_ones(c)
        rays = max(VOLUME_CHUNK_MIN_RAYS, VOLUME_CHUNK_ELEMENTS // (n * c))
        bounds = sweep.chunk_bounds(rays * n)
        for bi in range(b):
            with amp():
                tables = [[_pad_width(t) for t in form.fisheye_tables(gen, cam, sweep.feature_table(feats[bi, cam],
                                                                                                     cam), coords[cam])]
                          for cam in range(cams)]
            for bound in bounds:
                s, e = bound[0], bound[1]
                q0, q1 = s // n, e // n
                gathered = [[t.view(q1 - q0, n, -1) for t in sweep.gather_many(ts, cam, s, e,
                                                                                sweep.chunk_entries(bound, cam))]
                            for cam, ts in enumerate(tables)]
                with amp():
                    ref, tgt = form.combine(gen, gathered, columns[q0:q1], w, reference_out=reference[bi, q0:q1])
                # <ref, tgt> over channels as a matrix-vector product (faster than a reduction for small C).
                prod = torch.mul(ref.float(), tgt.float()).view(-1, c)
                torch.mv(prod, ones, out=corr[bi, q0:q1].view(-1))
                # Free this chunk's temporaries before the next chunk's are made (else both are held at once).
                del gathered, ref, tgt, prod
        corr.div_(norm)
        return reference.view(b, h, w, n, c).permute(0, 4, 1, 2, 3), corr.view(b, h, w, n)
