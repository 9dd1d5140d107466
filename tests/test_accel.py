"""The accelerations of romnistereo.accel equal the reference network: one parity suite over every registered
acceleration (outputs and all gradients, at sizes where it engages), the seam's rules, and the whole model."""

from __future__ import annotations

import copy
import logging
from collections.abc import Callable
from dataclasses import dataclass

import pytest
import torch
from torch import Tensor, nn

from test_accel_volumes import grids_with_edge_cases

from romnistereo.accel import BACKENDS, accelerate, applied_accelerations, refused_accelerations, registered
from romnistereo.accel.recompute import recompute as set_recompute
from romnistereo.model import (
    AdaptiveContext,
    AllWeighting,
    ConvBNReLU,
    ConvGRU,
    CostVolume,
    Interleaving,
    OppositeAdaptive,
    PanoConv2d,
    RomniStereo,
    UnaryExtractor,
)
from romnistereo.model.generators import PointwiseMLP


@dataclass
class Case:
    """A reference component, its inputs (the leaves whose gradients are compared) and how to call it."""

    acceleration: str
    build: Callable[[], nn.Module]
    inputs: Callable[[], list[Tensor]]
    run: Callable[[nn.Module, list[Tensor]], list[Tensor]]
    train: bool = True


def _call(module: nn.Module, inputs: list[Tensor]) -> list[Tensor]:
    return [module(*inputs)]


def _randn(*shape: int, seed: int = 0, channels_last: bool = False) -> Tensor:
    x = torch.randn(*shape, generator=torch.Generator().manual_seed(seed))
    return x.contiguous(memory_format=torch.channels_last) if channels_last else x


class VolumeStage(nn.Module):
    """The model's cost volume with its generator, as the model holds them."""

    def __init__(self, generator: nn.Module) -> None:
        super().__init__()
        self.volume_gen = generator
        self.cost_volume = CostVolume()

    def forward(self, feats: Tensor, grids: Tensor) -> list[Tensor]:
        reference, corr = self.cost_volume(feats, grids, self.volume_gen)
        pyramid = self.cost_volume.pyramid(corr)
        index = torch.rand(1, 1, *grids.shape[1:3], generator=torch.Generator().manual_seed(3)) * 18 - 1
        return [reference, corr, *(pyramid(index * s) for s in (1.0, 0.5, 0.9))]


def _cost_volume_case(generator: Callable[[], nn.Module], train: bool) -> Case:
    grids = grids_with_edge_cases(1, 16, 64, 16)  # the main job's update grid: 16 x 64, n = 16

    def build() -> nn.Module:
        torch.manual_seed(0)
        return VolumeStage(generator())

    return Case("cost_volume.fused", build, lambda: [_randn(1, 4, 4, 48, 50, seed=2)],
                lambda module, inputs: module(inputs[0], grids), train)


def _context_run(module: nn.Module, inputs: list[Tensor]) -> list[Tensor]:
    volume = inputs[0].permute(0, 4, 1, 2, 3)  # channels-last storage [B, h, w, n, C] seen as [B, C, h, w, n]
    hidden, context = module.initial(volume)
    g = torch.Generator().manual_seed(5)
    reads = [module.lookup(volume, torch.rand(2, 1, 16, 64, generator=g) * 20 - 2) for _ in range(3)]
    return [hidden, context, *reads]


def _gru_run(module: nn.Module, inputs: list[Tensor]) -> list[Tensor]:
    return [module(inputs[0], inputs[1], inputs[2])]


def _conv_bn(*args: int, **kwargs: int) -> Callable[[], nn.Module]:
    def build() -> nn.Module:
        torch.manual_seed(0)
        block = ConvBNReLU(*args, **kwargs)
        if block.bn is not None:  # non-trivial statistics for the eval-mode (folded) cases
            block.bn.running_mean.uniform_(-0.5, 0.5)
            block.bn.running_var.uniform_(0.5, 1.5)
        return block

    return build


CASES: dict[str, Case] = {
    # The extractor's layers at the main job's fisheye size (96 x 100 -> 48 x 50), C = 4 (C kernels), C = 32.
    "conv_bn_relu_c4_dilated_train": Case("extractor.conv_bn_relu", _conv_bn(4, 4, 3, padding=2, dilation=2),
                                          lambda: [_randn(4, 4, 48, 50, channels_last=True)], _call),
    "conv_bn_relu_c4_eval": Case("extractor.conv_bn_relu", _conv_bn(4, 4, 3),
                                 lambda: [_randn(4, 4, 48, 50, channels_last=True)], _call, train=False),
    "conv_bn_relu_first_layer": Case("extractor.conv_bn_relu", _conv_bn(1, 8, 5, 2, 2),
                                     lambda: [_randn(4, 1, 96, 100)], _call),
    "conv_bn_relu_c32_winograd": Case("extractor.conv_bn_relu", _conv_bn(32, 32, 3),
                                      lambda: [_randn(4, 32, 48, 50)], _call),
    "extractor_train": Case("extractor.layout", lambda: UnaryExtractor(4), lambda: [_randn(4, 1, 96, 100)], _call),
    "extractor_eval": Case("extractor.layout", lambda: UnaryExtractor(8), lambda: [_randn(4, 1, 96, 100)], _call,
                           train=False),
    "cost_volume_opposite_adaptive": _cost_volume_case(lambda: OppositeAdaptive(4, grid_embedding=True), True),
    "cost_volume_opposite_adaptive_eval": _cost_volume_case(lambda: OppositeAdaptive(4, grid_embedding=True), False),
    "cost_volume_no_grid_embedding": _cost_volume_case(lambda: OppositeAdaptive(4, grid_embedding=False), True),
    "cost_volume_all_weighting": _cost_volume_case(lambda: AllWeighting(4, grid_embedding=True), True),
    "cost_volume_all_weighting_eval": _cost_volume_case(lambda: AllWeighting(4), False),
    "cost_volume_interleaving": _cost_volume_case(lambda: Interleaving(4), True),
    "context": Case("context.channels_last", lambda: AdaptiveContext(4, 8),
                    lambda: [_randn(2, 16, 64, 16, 4)], _context_run),
    "context_clamped": Case("context.channels_last", lambda: AdaptiveContext(4, 8, zero_beyond_last_plane=False),
                            lambda: [_randn(2, 16, 64, 16, 4)], _context_run),
    # The update block's convs at an update grid where Winograd engages (the paper's is 80 x 320).
    "pano_conv_3x3": Case("update.fast_conv", lambda: PanoConv2d(128, 127, 3, 1),
                          lambda: [_randn(1, 128, 40, 80)], _call),
    "pano_conv_circular": Case("update.fast_conv", lambda: PanoConv2d(64, 64, 3, 1, "circular"),
                               lambda: [_randn(1, 64, 40, 80)], _call),
    "pano_conv_single_input_7x7": Case("update.fast_conv", lambda: PanoConv2d(1, 64, 7, 3),
                                       lambda: [_randn(1, 1, 40, 80)], _call),
    "pano_conv_pointwise": Case("update.fast_conv", lambda: PanoConv2d(36, 64, 1, 0),
                                lambda: [_randn(1, 36, 40, 80)], _call),
    "pano_conv_single_output": Case("update.fast_conv", lambda: PanoConv2d(128, 1, 3, 1),
                                    lambda: [_randn(1, 128, 40, 80)], _call),
    "gru": Case("update.fused_gru_gates", lambda: ConvGRU(8, 4 + 128),
                lambda: [_randn(1, 8, 40, 80, seed=1), _randn(1, 4, 40, 80, seed=2), _randn(1, 128, 40, 80, seed=3)],
                _gru_run),
    "gru_wide": Case("update.fused_gru_gates", lambda: ConvGRU(128, 64 + 128),
                     lambda: [_randn(1, 128, 40, 80, seed=1), _randn(1, 64, 40, 80, seed=2),
                              _randn(1, 128, 40, 80, seed=3)], _gru_run),
}


def _outputs_and_grads(module: nn.Module, case: Case) -> tuple[list[Tensor], list[Tensor]]:
    module.train(case.train)
    inputs = [x.clone().requires_grad_() for x in case.inputs()]
    params = [p for p in module.parameters()]
    outputs = case.run(module, inputs)
    g = torch.Generator().manual_seed(7)
    loss = sum((out * torch.randn(out.shape, generator=g)).sum() for out in outputs)
    grads = torch.autograd.grad(loss, inputs + params, allow_unused=True)
    return [o.detach() for o in outputs], [torch.zeros(()) if gr is None else gr for gr in grads]


def _assert_same_outputs_and_grads(fast: nn.Module, reference: nn.Module, case: Case, name: str) -> None:
    ref_out, ref_grads = _outputs_and_grads(reference, case)
    fast_out, fast_grads = _outputs_and_grads(fast, case)
    # Winograd and the fused sums change the rounding only: the tolerance is relative to the output scale.
    for k, (a, b) in enumerate(zip(fast_out, ref_out)):
        scale = b.abs().max().item() + 1e-6
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4 * scale, msg=f"{name}: output {k}")
    # Gradients: a conv bias followed by BatchNorm in training has a true gradient of 0 (rounding noise on both
    # sides), so the tolerance is relative to the largest gradient of the case.
    scale = max(g.abs().max().item() for g in ref_grads) + 1e-6
    for k, (a, b) in enumerate(zip(fast_grads, ref_grads)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4 * scale, msg=f"{name}: gradient {k}")


def test_every_registered_acceleration_has_a_parity_case() -> None:
    assert {c.acceleration for c in CASES.values()} == {a.name for a in registered()}


@pytest.mark.parametrize("name", sorted(CASES))
def test_acceleration_equals_the_reference(name: str) -> None:
    case = CASES[name]
    reference = case.build()
    fast = copy.deepcopy(reference)
    applied = accelerate(fast, "auto", "cpu")
    assert case.acceleration in applied, f"{case.acceleration} did not engage ({applied})"
    assert refused_accelerations(fast, "auto", "cpu") == []
    _assert_same_outputs_and_grads(fast, reference, case, name)
    if case.train:
        # The BatchNorm running statistics are updated the same way.
        for (buffer, a), b in zip(fast.named_buffers(), reference.buffers()):
            torch.testing.assert_close(a.float(), b.float(), rtol=1e-5, atol=1e-6, msg=f"{name}: {buffer}")


def _grids(seed: int = 0) -> Tensor:
    return grids_with_edge_cases(seed, 16, 64, 16)


@pytest.mark.parametrize("recompute", ["none", "light", "all"])
@pytest.mark.parametrize("generator", ["opposite_adaptive", "all_weighting", "interleaving"])
def test_accelerated_model_equals_the_reference(generator: str, recompute: str) -> None:
    factories = {"opposite_adaptive": None, "all_weighting": lambda channels: AllWeighting(channels),
                 "interleaving": lambda channels: Interleaving(channels)}
    torch.manual_seed(0)
    reference = set_recompute(RomniStereo(base_channel=4, num_invdepth=32, iters=3,
                                          volume_generator=factories[generator]), recompute)
    fast = copy.deepcopy(reference)
    assert "cost_volume.fused" in accelerate(fast, "auto")
    imgs, grids = torch.randn(1, 4, 1, 96, 100, generator=torch.Generator().manual_seed(1)), _grids()
    losses = []
    for model in (reference, fast):
        model.train()
        losses.append(sum(p.abs().mean() for p in model(imgs, grids)))
        losses[-1].backward()
    torch.testing.assert_close(losses[1], losses[0], rtol=1e-5, atol=1e-6)
    scale = max(p.grad.abs().max().item() for p in reference.parameters() if p.grad is not None)
    for (name, a), b in zip(fast.named_parameters(), reference.parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-4, atol=1e-4 * scale, msg=name)
    with torch.no_grad():
        got = fast.eval()(imgs, grids, test_mode=True)
        expected = reference.eval()(imgs, grids, test_mode=True)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-4)


class DoubledConv(PanoConv2d):
    """A researcher's gate conv: twice the plain conv's output."""

    def forward(self, x: Tensor) -> Tensor:
        return 2 * super().forward(x)


class ScaledMLP(PointwiseMLP):
    """A researcher's weighting MLP: three times the plain MLP's logits."""

    def forward(self, parts: list[Tensor]) -> Tensor:
        return 3 * super().forward(parts)


class ShiftedBatchNorm(nn.BatchNorm2d):
    """A researcher's normalisation: the plain BatchNorm's output shifted by 0.5."""

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(x) + 0.5


class ScaleHook:
    """A forward hook that scales every tensor its module returns by 1.5 and records the batch sizes it saw; as a
    pre-hook (``pre=True``) it doubles the first input instead."""

    def __init__(self, pre: bool = False) -> None:
        self.pre = pre
        self.batches: list[int] = []

    def __call__(self, module: nn.Module, inputs: tuple, output: object = None) -> object:
        if self.pre:
            self.batches.append(inputs[0].shape[0])
            return (2 * inputs[0], *inputs[1:])
        outs = output if isinstance(output, tuple) else (output,)
        self.batches.append(outs[0].shape[0])
        scaled = tuple(1.5 * o for o in outs)
        return scaled if isinstance(output, tuple) else scaled[0]

    def register(self, module: nn.Module) -> ScaleHook:
        if self.pre:
            module.register_forward_pre_hook(self)
        else:
            module.register_forward_hook(self)
        return self


def _subclass(path: str, cls: type[nn.Module]) -> Callable[[nn.Module], None]:
    def modify(module: nn.Module) -> None:
        module.get_submodule(path).__class__ = cls  # the same parameters, the subclass's forward

    return modify


def _hook(path: str, pre: bool = False) -> Callable[[nn.Module], ScaleHook]:
    return lambda module: ScaleHook(pre).register(module.get_submodule(path))


@dataclass
class Bypass:
    """A parity case (:data:`CASES`) whose component has a subclassed submodule or a hook the acceleration would
    bypass: the acceleration must leave the component at ``path`` on the reference path."""

    case: str
    modify: Callable[[nn.Module], ScaleHook | None]
    path: str
    reason: str
    still_applied: tuple[str, ...] = ()  # other accelerations that still engage


BYPASSES: dict[str, Bypass] = {
    "gru_subclassed_gate": Bypass("gru", _subclass("convz", DoubledConv), "",
                                  f"convz is a {__name__}.DoubledConv (a subclass of PanoConv2d)",
                                  ("update.fast_conv",)),
    "gru_hooked_gate": Bypass("gru", _hook("convr"), "", "convr has a forward hook", ("update.fast_conv",)),
    "gru_wide_pre_hooked_gate": Bypass("gru_wide", _hook("convz", pre=True), "", "convz has a forward pre-hook",
                                       ("update.fast_conv",)),
    "opposite_adaptive_subclassed_mapping": Bypass(
        "cost_volume_opposite_adaptive", _subclass("volume_gen.reference_mapping", ScaledMLP), "cost_volume",
        f"volume_gen.reference_mapping is a {__name__}.ScaledMLP (a subclass of PointwiseMLP)"),
    "opposite_adaptive_eval_subclassed_mapping": Bypass(
        "cost_volume_opposite_adaptive_eval", _subclass("volume_gen.reference_mapping", ScaledMLP), "cost_volume",
        f"volume_gen.reference_mapping is a {__name__}.ScaledMLP"),
    "all_weighting_hooked_mapping": Bypass("cost_volume_all_weighting", _hook("volume_gen.target_mapping"),
                                           "cost_volume", "volume_gen.target_mapping has a forward hook"),
    "interleaving_hooked_generator": Bypass("cost_volume_interleaving", _hook("volume_gen"), "cost_volume",
                                            "volume_gen has a forward hook"),
    "conv_bn_relu_subclassed_bn": Bypass("conv_bn_relu_c4_eval", _subclass("bn", ShiftedBatchNorm), "",
                                         f"bn is a {__name__}.ShiftedBatchNorm (a subclass of BatchNorm2d)"),
    # Its own hooks run around the fast forward (conv_bn_relu stays); the extractor's layout pass would call the
    # hooked layer one image at a time.
    "extractor_hooked_layer": Bypass("extractor_eval", _hook("layers.3"), "", "layers.3 has a forward hook",
                                     ("extractor.conv_bn_relu",)),
}


@pytest.mark.parametrize("name", sorted(BYPASSES))
def test_a_subclassed_or_hooked_submodule_keeps_the_reference_path(name: str,
                                                                   caplog: pytest.LogCaptureFixture) -> None:
    bypass = BYPASSES[name]
    case = CASES[bypass.case]
    reference = case.build()
    fast = copy.deepcopy(reference)
    ref_hook, fast_hook = bypass.modify(reference), bypass.modify(fast)
    with caplog.at_level(logging.INFO, logger="romnistereo.accel.registry"):
        applied = accelerate(fast, "auto", "cpu")
    target = next(a.target for a in registered() if a.name == case.acceleration)
    assert case.acceleration not in applied and set(bypass.still_applied) <= set(applied), applied
    assert type(fast.get_submodule(bypass.path)) is target
    where = f"{case.acceleration} at {bypass.path or type(fast).__name__}: "
    refused = refused_accelerations(fast, "auto", "cpu")
    assert len(refused) == 1 and refused[0].startswith(where) and bypass.reason in refused[0], refused
    assert where in caplog.text and bypass.reason in caplog.text
    _assert_same_outputs_and_grads(fast, reference, case, name)
    with torch.no_grad():  # the inference paths (the extractor's one image at a time, the fused volume's chunks)
        for k, (a, b) in enumerate(zip(case.run(fast, case.inputs()), case.run(reference, case.inputs()))):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4 * (b.abs().max().item() + 1e-6),
                                       msg=f"{name}: inference output {k}")
    if ref_hook is not None:
        assert fast_hook.batches == ref_hook.batches and ref_hook.batches  # the hook ran, as often, on the same batch


def test_a_global_module_hook_keeps_the_fused_gates_off() -> None:
    torch.manual_seed(0)
    gru = ConvGRU(8, 4 + 128)
    calls: list[str] = []
    handle = torch.nn.modules.module.register_module_forward_hook(
        lambda module, inputs, output: calls.append(type(module).__name__) if isinstance(module, PanoConv2d) else None)
    try:
        applied = accelerate(gru, "auto", "cpu")
        assert applied == ["update.fast_conv"]
        refused = refused_accelerations(gru, "auto", "cpu")
        assert refused == ["update.fused_gru_gates at ConvGRU: a global module forward hook is registered, which the "
                           "fast path would not run on convz"]
        gru(torch.randn(1, 8, 4, 6), torch.randn(1, 132, 4, 6))
        assert calls == ["FastPanoConv2d"] * 3  # convz, convr, convq, each through its own call
    finally:
        handle.remove()
    assert accelerate(gru, "auto", "cpu") == ["update.fast_conv", "update.fused_gru_gates"]


def test_the_main_jobs_network_gets_every_acceleration() -> None:
    model = RomniStereo(base_channel=4, num_invdepth=32)
    assert accelerate(model, "auto", "cpu") == sorted(a.name for a in registered())
    assert refused_accelerations(model, "auto", "cpu") == [] and refused_accelerations(model, "reference") == []


class SharpWeighting(OppositeAdaptive):
    """A researcher's variant: the opposite weights sharpened (squared logits' sign kept)."""

    def weights(self, volumes: list[Tensor], grids: Tensor) -> tuple[Tensor, Tensor]:
        w_f, w_r = super().weights(volumes, grids)
        return w_f**2, w_r**2


def test_a_subclass_keeps_its_own_formula_under_auto() -> None:
    torch.manual_seed(0)
    model = RomniStereo(base_channel=4, num_invdepth=32, iters=2, volume_generator=SharpWeighting)
    parent = copy.deepcopy(model)
    parent.volume_gen.__class__ = OppositeAdaptive  # the same parameters, the parent's formula
    reference = copy.deepcopy(model)
    applied = accelerate(model, "auto")
    assert "cost_volume.fused" not in applied and "cost_volume.fused" in accelerate(parent, "auto")
    assert refused_accelerations(model) == [
        f"cost_volume.fused at cost_volume: volume_gen is a {__name__}.SharpWeighting, which has no fused form "
        "(those of: AllWeighting, Interleaving, OppositeAdaptive)"]
    assert type(model.volume_gen) is SharpWeighting
    imgs, grids = torch.randn(1, 4, 1, 96, 100), _grids()

    def grads(m: RomniStereo) -> list[Tensor]:
        m.train()
        loss = sum(p.abs().mean() for p in m(imgs, grids))
        return list(torch.autograd.grad(loss, list(m.volume_gen.parameters())))

    own, ref, par = grads(model), grads(reference), grads(parent)
    for a, b in zip(own, ref):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)
    assert any(not torch.allclose(a, b, rtol=1e-3, atol=1e-7) for a, b in zip(own, par)), \
        "the variant's gradients equal the parent's formula: its weighting was not used"


def test_reference_backend_undoes_auto_and_nothing_changes_the_state() -> None:
    model = RomniStereo(base_channel=4, num_invdepth=32)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    classes = [type(m) for m in model.modules()]
    applied = accelerate(model, "auto")
    assert applied == applied_accelerations(model) and applied
    assert model.state_dict().keys() == state.keys()
    assert accelerate(model, "reference") == [] and applied_accelerations(model) == []
    assert [type(m) for m in model.modules()] == classes
    for key, value in model.state_dict().items():
        assert torch.equal(value, state[key]), key


def test_accelerations_follow_the_device() -> None:
    model = RomniStereo(base_channel=4, num_invdepth=32)
    assert accelerate(model, "auto", device="cpu")
    # Every acceleration here is for the CPU: on CUDA (or MPS) the reference network runs.
    assert accelerate(model, "auto", device="cuda") == []
    assert accelerate(model, "auto", device="cpu", dtype=torch.float64) == []


def test_an_unknown_backend_names_the_key() -> None:
    with pytest.raises(ValueError, match=r"model\.backend must be one of auto, reference"):
        accelerate(RomniStereo(base_channel=4), "fast")
    assert BACKENDS == ("auto", "reference")
