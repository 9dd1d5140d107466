"""Cheap recomputation of saved activations: same gradients, fewer tensors kept, recomputed once when needed."""

from __future__ import annotations

import warnings
import weakref

import pytest
import torch
import torch.nn.functional as F

from romnistereo.accel import accelerate
from romnistereo.model import MotionEncoder, RomniStereo
from romnistereo.accel.recompute import CheapRecompute, _Recipe, recompute, recompute_level
from test_accel_volumes import grids_with_edge_cases


def _head_case(enabled: bool, counter: list[int]) -> tuple[list[torch.Tensor], weakref.ref]:
    """relu(conv1(x)) -> conv2, the hidden layer under cheap(); returns the gradients and a weak reference to it."""
    torch.manual_seed(0)
    x = torch.randn(1, 3, 12, 14, requires_grad=True)
    w1 = torch.randn(16, 3, 3, 3, requires_grad=True)
    w2 = torch.randn(2, 16, 3, 3, requires_grad=True)

    def hidden(t: torch.Tensor) -> torch.Tensor:
        counter[0] += 1
        return F.relu(F.conv2d(t, w1, padding=1), inplace=True)

    with CheapRecompute(enabled) as rc:
        a = rc.cheap(hidden, x)
        out = F.conv2d(a, w2, padding=1)  # keeps a (its weight gradient needs it), and ReLU kept it too
    ref = weakref.ref(a)
    del a
    alive = ref
    grads = list(torch.autograd.grad(out.square().sum(), [x, w1, w2]))
    return grads, alive


def test_cheap_output_is_not_kept_and_gradients_are_unchanged() -> None:
    plain_calls, cheap_calls = [0], [0]
    expected, _ = _head_case(False, plain_calls)
    got, _ = _head_case(True, cheap_calls)
    for g, e in zip(got, expected):
        assert torch.equal(g, e)
    # Forward once, and recomputed once for both of its uses (the ReLU's and conv2's backward).
    assert plain_calls == [1] and cheap_calls == [2]


def test_autograd_holds_no_reference_to_a_cheap_output() -> None:
    torch.manual_seed(0)
    x = torch.randn(2, 5, requires_grad=True)
    for enabled, kept in ((False, True), (True, False)):
        with CheapRecompute(enabled) as rc:
            a = rc.cheap(torch.sigmoid, x)  # sigmoid keeps its output
            loss = (a * a).sum()  # so does the product, twice
        ref = weakref.ref(a)
        del a
        assert (ref() is not None) == kept
        (g,) = torch.autograd.grad(loss, [x])
        s = torch.sigmoid(x.detach())
        torch.testing.assert_close(g, 2 * s * s * (1 - s))


def test_a_cheap_output_changed_in_place_is_kept_as_usual() -> None:
    """A recipe would give the value before the change: the scope keeps the changed tensor instead."""
    torch.manual_seed(0)
    x = torch.randn(4, 3, requires_grad=True)
    w = torch.randn(3, 2, requires_grad=True)
    with CheapRecompute() as rc:
        a = rc.cheap(torch.exp, x)
        b = a * 1.0
        b.add_(1.0)  # b is not marked
        a2 = rc.cheap(lambda t: t * 2.0, x)
        a2.mul_(3.0)  # marked, then changed: its later saves keep it
        loss = (b @ w).sum() + (a2 @ w).sum()
    gx, gw = torch.autograd.grad(loss, [x, w])
    torch.testing.assert_close(gw, ((torch.exp(x) + 1) + 6 * x).detach().t().sum(1, keepdim=True).expand(3, 2))
    torch.testing.assert_close(gx, (torch.exp(x) * w.sum(1) + 6 * w.sum(1)).detach())


def test_recompute_as_uses_the_given_recipe() -> None:
    torch.manual_seed(0)
    x = torch.randn(6, requires_grad=True)
    calls = []
    with CheapRecompute() as rc:
        y = torch.exp(x)
        rc.recompute_as(y, lambda t: calls.append("recipe") or torch.exp(t), x)
        loss = (y * y).sum()  # both factors' saves are the recipe
    (g,) = torch.autograd.grad(loss, [x])
    torch.testing.assert_close(g, 2 * torch.exp(x.detach()) ** 2)
    assert calls == ["recipe"]


def test_scope_is_plain_outside_grad_mode() -> None:
    with torch.no_grad(), CheapRecompute() as rc:
        out = rc.cheap(torch.exp, torch.zeros(3))
    assert torch.equal(out, torch.ones(3))


@pytest.mark.parametrize(("size", "precision", "level"), [("small", "fp32", "cheap"), ("fast-path", "fp32", "cheap"),
                                                         ("small", "bf16", "cheap"), ("fast-path", "fp32", "light")])
def test_model_recompute_gives_the_same_training_step(size: str, precision: str, level: str) -> None:
    """RomniStereo keeping every activation and recomputing the cheap ones (the extractor, the update block's cheap
    parts): the same predictions, gradients (bit for bit) and BatchNorm statistics; at "fast-path" size the update
    block's Winograd convs take part, and in bf16 mode the recomputation runs under autocast as the forward pass
    did."""
    torch.manual_seed(0)
    kwargs = dict(base_channel=4, num_invdepth=16, iters=2, precision=precision)
    a = RomniStereo(**kwargs)
    b = recompute(RomniStereo(**kwargs), level)
    b.load_state_dict(a.state_dict())
    if size == "small":
        imgs, grids = torch.randn(1, 4, 1, 32, 40), grids_with_edge_cases()
    else:
        imgs, grids = torch.randn(1, 4, 1, 64, 80), grids_with_edge_cases(h=32, w=64, n=8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # bf16 emulated on a CPU without bf16 units
        pa, pb = a(imgs, grids), b(imgs, grids)
    for x, y in zip(pa, pb):
        assert torch.equal(x, y)
    la, lb = sum(p.square().mean() for p in pa), sum(p.square().mean() for p in pb)
    la.backward()
    lb.backward()
    for (name, qa), qb in zip(a.named_parameters(), b.parameters()):
        assert torch.equal(qb.grad, qa.grad), name
    for (name, ba), bb in zip(a.named_buffers(), b.buffers()):
        torch.testing.assert_close(bb, ba, msg=name)


def test_model_recompute_keeps_no_extractor_activation() -> None:
    """Recomputing ('light', the default) the training forward pass keeps none of the extractor's feature maps of
    the four cameras (the extractor runs again in the backward pass); with 'none', every layer's are kept."""
    torch.manual_seed(0)
    imgs, grids = torch.randn(1, 4, 1, 32, 40), grids_with_edge_cases()
    kept = {}
    for level in ("none", "light"):
        model = recompute(RomniStereo(base_channel=4, num_invdepth=16, iters=1), level)
        accelerate(model, "auto")  # as runs do (the reference sweep keeps the extractor's output, its own input)
        shapes = []

        def pack(t: torch.Tensor, shapes: list = shapes) -> torch.Tensor:
            shapes.append(tuple(t.shape))
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            model(imgs, grids)
        kept[level] = sum(s == (4, 4, 16, 20) for s in shapes)  # [cameras, C, H/2, W/2]
    assert kept["none"] >= 16 and kept["light"] == 0


@pytest.mark.parametrize("backend", ["reference", "auto"])
@pytest.mark.parametrize("level", ["none", "light", "cheap"])
def test_recompute_levels_recompute_their_parts(level: str, backend: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """What a training step's backward pass recomputes in the update block, per level: 'light' the GRU input's
    concatenation and the motion encoder's first layers; 'cheap' also the residual and mask heads' hidden layers;
    'none' nothing. Each once per iteration, with the accelerations (the fused GRU, the fast convs) applied or not."""
    recomputed: list[str] = []
    value = _Recipe.value

    def recording(self: _Recipe) -> torch.Tensor:
        if self._value is None:
            recomputed.append(self.fn.__qualname__)
        return value(self)

    monkeypatch.setattr(_Recipe, "value", recording)
    torch.manual_seed(0)
    model = recompute(RomniStereo(base_channel=4, num_invdepth=16, iters=2), level)
    assert ("update.fused_gru_gates" in accelerate(model, backend)) == (backend == "auto")
    sum(p.mean() for p in model(torch.randn(1, 4, 1, 32, 40), grids_with_edge_cases())).backward()
    light = ["_cat_channels", "_motion_encoder.<locals>.corr_layer", "_motion_encoder.<locals>.index_layer"]
    heads = ["_depth_head.<locals>.hidden", "_mask_head.<locals>.hidden"]
    expected = {"none": [], "light": light, "cheap": [*light, *heads]}[level]
    assert sorted(recomputed) == sorted(expected * 2)


def test_a_level_replaces_the_one_before_and_leaves_the_weights_alone() -> None:
    """``recompute`` undoes the level set before; no level adds or renames a parameter or buffer."""
    model = RomniStereo(base_channel=4, num_invdepth=16, iters=1)
    keys = list(model.state_dict())
    for level in ("cheap", "all", "light"):
        assert recompute_level(recompute(model, level)) == level
        assert list(model.state_dict()) == keys
    recompute(model, "none")
    assert recompute_level(model) == "none"
    assert not any("forward" in m.__dict__ for m in model.modules())
    with pytest.raises(ValueError, match=r"model\.recompute must be one of none, light, cheap, all, got 'most'"):
        recompute(model, "most")


def test_a_subclassed_component_keeps_its_activations() -> None:
    """The motion encoder's recomputing forward restates the reference's: a subclass (a researcher's variant) is
    left to its own forward, and the rest of the level still applies."""

    class Variant(MotionEncoder):
        pass

    model = RomniStereo(base_channel=4, num_invdepth=16, iters=1)
    model.update_block.encoder.__class__ = Variant
    recompute(model, "light")
    assert "forward" not in model.update_block.encoder.__dict__
    assert recompute_level(model) == "light" and "forward" in model.update_block.gru.__dict__


def test_recomputation_runs_under_the_forward_autocast_state() -> None:
    """A cheap function run under bf16 autocast is recomputed under it too (same dtype and values)."""
    torch.manual_seed(0)
    x = torch.randn(1, 4, 10, 12, requires_grad=True)
    w1, w2 = torch.randn(8, 4, 3, 3, requires_grad=True), torch.randn(2, 8, 3, 3, requires_grad=True)

    def run(enabled: bool) -> list[torch.Tensor]:
        with torch.autocast("cpu", dtype=torch.bfloat16), CheapRecompute(enabled) as rc:
            a = rc.cheap(lambda t: F.relu(F.conv2d(t, w1, padding=1)), x)
            out = F.conv2d(a, w2, padding=1)
        assert a.dtype == torch.bfloat16
        return list(torch.autograd.grad(out.float().square().sum(), [x, w1, w2]))

    for g, e in zip(run(True), run(False)):
        assert torch.equal(g, e)


def test_a_recipe_that_does_not_reproduce_its_tensor_is_an_error() -> None:
    x = torch.randn(3, requires_grad=True)
    calls = [0]

    def flaky(t: torch.Tensor) -> torch.Tensor:
        calls[0] += 1
        return torch.exp(t) if calls[0] == 1 else torch.exp(t).double()

    with CheapRecompute() as rc:
        loss = (rc.cheap(flaky, x) ** 2).sum()
    with pytest.raises(RuntimeError, match="recomputing a saved activation"):
        loss.backward()
