"""The C kernels' torch.library operators (romnistereo.accel.native.ops): argument checks before any pointer
reaches C, torch.library.opcheck, the profiler's view, and the availability checks without a compiler."""

from __future__ import annotations

import os
import shutil
import warnings
from collections.abc import Callable

import pytest
import torch

from romnistereo.accel import native
from romnistereo.accel.native import build, ops

needs_cc = pytest.mark.skipif(shutil.which(os.environ.get("CC") or "cc") is None, reason="no C compiler")

_G = torch.Generator().manual_seed(0)


def _randn(*shape: int) -> torch.Tensor:
    return torch.randn(*shape, generator=_G)


def _cl(*shape: int) -> torch.Tensor:
    return _randn(*shape).contiguous(memory_format=torch.channels_last)


def _corr_args() -> dict[str, object]:
    # 2 levels of 6 and 3 planes, each framed by zero planes: P = 8 + 5.
    return {"flat": _randn(2, 3, 5, 13), "pos": _randn(2, 3, 5) * 4 + 3, "first": torch.tensor([1, 9]),
            "size": torch.tensor([6, 3]), "radius": 2}


def _corr_backward_args() -> dict[str, object]:
    a = _corr_args()
    return {"buffer": torch.zeros(2, 3, 5, 13), "grad": _randn(2, 10, 3, 5), "pos": a["pos"], "first": a["first"],
            "size": a["size"], "radius": 2}


def _blend_args(second: bool = False) -> dict[str, object]:
    p, c = 70, 4
    return {"g_ref": _randn(p, c), "g_corr": _randn(p), "other": _randn(p, c), "diff": _randn(p, c),
            "hidden": _randn(p, c).relu(), "weight": torch.rand(p, generator=_G), "w2": _randn(c), "inv": 0.5,
            "second": second, "g_vol": torch.zeros(p, c), "g_hid": torch.zeros(p, c)}


def _smallconv_args() -> dict[str, object]:
    return {"x": _cl(2, 4, 6, 11), "weight": _randn(4, 4, 3, 3), "bias": _randn(4), "dilation": 2}


def _smallconv_wgrad_args() -> dict[str, object]:
    return {"x": _cl(2, 4, 6, 11), "grad": _cl(2, 4, 6, 11), "dilation": 2}


def _tiles_args() -> dict[str, object]:
    # x [2, 3, 9, 14], padding (1, 1): grad [2, 5, 9, 14], tx = 3; tile rows 1 .. 1 + 1.
    return {"x": _randn(2, 3, 9, 14), "grad": _randn(2, 5, 9, 14), "ph": 1, "pw": 1, "y0": 1, "rows": 1,
            "u": torch.zeros(64, 5, 6), "v": torch.zeros(64, 3, 6)}


#: op name -> (its arguments by name, the tensor arguments whose strides must be contiguous, channels-last ones)
CASES: dict[str, tuple[Callable[[], dict[str, object]], tuple[str, ...], tuple[str, ...]]] = {
    "corr_lookup": (_corr_args, ("flat", "pos", "first", "size"), ()),
    "corr_lookup_backward": (_corr_backward_args, ("buffer", "grad", "pos", "first", "size"), ()),
    "blend_backward": (_blend_args, ("g_ref", "g_corr", "other", "diff", "hidden", "weight", "w2", "g_vol", "g_hid"),
                       ()),
    "smallconv3x3": (_smallconv_args, (), ("x",)),
    "smallconv3x3_weight_grad": (_smallconv_wgrad_args, (), ("x", "grad")),
    "winograd_tiles": (_tiles_args, ("x", "grad", "u", "v"), ()),
}
FAMILIES = {"corr_lookup": "corr", "corr_lookup_backward": "corr", "blend_backward": "volumes",
            "smallconv3x3": "smallconv", "smallconv3x3_weight_grad": "smallconv", "winograd_tiles": "winograd"}


def _op(name: str) -> torch._ops.OpOverload:
    return getattr(torch.ops.romni, name).default


def _tensor_args(name: str) -> list[str]:
    args = CASES[name][0]()
    return [k for k, v in args.items() if isinstance(v, torch.Tensor)]


def _non_contiguous(t: torch.Tensor, channels_last: bool) -> torch.Tensor:
    """The same values and shape with other strides: NCHW for a channels-last argument, else every second
    element of a buffer twice as long in the last dimension."""
    if channels_last:
        return t.contiguous()
    wide = t.new_zeros(*t.shape[:-1], 2 * t.shape[-1])
    wide[..., ::2] = t
    return wide[..., ::2]


def _call(name: str, args: dict[str, object]) -> object:
    return _op(name)(*args.values())


REJECTIONS = [(op, arg, how) for op in CASES for arg in _tensor_args(op) for how in ("shape", "dtype", "meta")]
REJECTIONS += [(op, arg, "strides") for op, (_, flat, cl) in CASES.items() for arg in flat + cl]


@needs_cc
@pytest.mark.parametrize(("op", "arg", "how"), REJECTIONS, ids=["-".join(r) for r in REJECTIONS])
def test_ops_reject_bad_arguments_by_name(op: str, arg: str, how: str) -> None:
    """A wrong shape (one more dimension), dtype (float64, or int32 for the int64 tables), device (a meta tensor) or
    layout of any one argument raises a ValueError naming the op and the argument; the others stay valid."""
    args = CASES[op][0]()
    t = args[arg]
    assert isinstance(t, torch.Tensor)
    if how == "shape":
        args[arg] = t.unsqueeze(0)
    elif how == "dtype":
        args[arg] = t.to(torch.int32 if t.dtype == torch.int64 else torch.float64)
    elif how == "meta":
        args[arg] = t.to("meta")
    else:
        args[arg] = _non_contiguous(t, arg in CASES[op][2])
        assert not args[arg].is_contiguous() or arg in CASES[op][2]
    with pytest.raises(ValueError, match=rf"^romni::{op}: {arg} must "):
        _call(op, args)


@needs_cc
def test_ops_reject_values_that_would_index_outside_their_buffers() -> None:
    args = _corr_args()
    args["first"] = torch.tensor([1, 10])  # level 1's trailing zero plane at 13: past the row
    with pytest.raises(ValueError, match=r"romni::corr_lookup: level 1 \(first\[1\] = 10, size\[1\] = 3\)"):
        _call("corr_lookup", args)
    args = _corr_backward_args()
    args["size"] = torch.tensor([-1, 3])
    with pytest.raises(ValueError, match=r"romni::corr_lookup_backward: level 0"):
        _call("corr_lookup_backward", args)
    args = _corr_args()
    args["radius"] = 64  # 2 levels x 129 samples: more than the kernel's buffer
    with pytest.raises(ValueError, match=r"romni::corr_lookup: levels \* \(2 radius \+ 1\) must be at most 256"):
        _call("corr_lookup", args)
    args = _blend_args()
    args["g_hid"] = None
    with pytest.raises(ValueError, match=r"romni::blend_backward: g_hid must be given unless second"):
        _call("blend_backward", args)
    args = _blend_args()
    args = {k: (v.new_zeros(v.shape[0], 300) if k in ("other", "diff", "hidden", "g_vol", "g_ref", "g_hid") else v)
            for k, v in args.items()}
    with pytest.raises(ValueError, match=r"romni::blend_backward: other must have at most 256 channels"):
        _call("blend_backward", args)
    args = _smallconv_args()
    args["x"] = _cl(2, 8, 6, 11)
    with pytest.raises(ValueError, match=r"romni::smallconv3x3: x must have 4 channels"):
        _call("smallconv3x3", args)
    args = _smallconv_wgrad_args()
    args["dilation"] = 0
    with pytest.raises(ValueError, match=r"romni::smallconv3x3_weight_grad: dilation must be >= 1"):
        _call("smallconv3x3_weight_grad", args)
    args = _tiles_args()
    args["rows"] = 2  # u and v hold one tile row
    with pytest.raises(ValueError, match=r"romni::winograd_tiles: u must have shape \[64, 5, 12\]"):
        _call("winograd_tiles", args)
    args = _tiles_args()
    args["pw"] = 0  # grad is the output of a conv padded by 1
    with pytest.raises(ValueError, match=r"romni::winograd_tiles: grad must have shape \[2, 5, 9, 12\]"):
        _call("winograd_tiles", args)
    args = _tiles_args()
    args["ph"] = 3
    with pytest.raises(ValueError, match=r"romni::winograd_tiles: the padding \(ph, pw\) of a 3x3 conv"):
        _call("winograd_tiles", args)


def _opcheck_cases() -> list[tuple[str, dict[str, object]]]:
    cases = []
    for name, (make, _, _) in CASES.items():
        cases.append((name, make()))
    conv = _smallconv_args()
    for k in ("x", "weight", "bias"):
        conv[k] = conv[k].requires_grad_()
    cases.append(("smallconv3x3", conv))
    conv = _smallconv_args()
    conv["bias"] = None
    conv["weight"] = conv["weight"].requires_grad_()
    cases.append(("smallconv3x3", conv))
    cases.append(("blend_backward", {**_blend_args(second=True), "g_ref": None, "g_hid": None}))
    cases.append(("blend_backward", {**_blend_args(), "g_corr": None}))
    return cases


OPCHECK = _opcheck_cases()


@needs_cc
@pytest.mark.parametrize(("op", "args"), OPCHECK, ids=[f"{op}-{i}" for i, (op, _) in enumerate(OPCHECK)])
def test_opcheck(op: str, args: dict[str, object]) -> None:
    """Schema (incl. the declared mutations), fake implementation and autograd registration of every op."""
    torch.library.opcheck(_op(op), tuple(args.values()))


NOT_DIFFERENTIABLE = [("corr_lookup", "flat"), ("corr_lookup", "pos"), ("corr_lookup_backward", "grad"),
                      ("blend_backward", "other"), ("smallconv3x3_weight_grad", "grad"), ("winograd_tiles", "x")]


@needs_cc
@pytest.mark.parametrize(("op", "arg"), NOT_DIFFERENTIABLE)
def test_ops_without_a_derivative_refuse_inputs_that_require_grad(op: str, arg: str) -> None:
    args = CASES[op][0]()
    args[arg] = args[arg].requires_grad_()
    with pytest.raises(RuntimeError, match=rf"romni::{op} has no derivative"):
        _call(op, args)
    with torch.no_grad():
        _call(op, args)


@needs_cc
def test_the_profiler_sees_every_op() -> None:
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for name, (make, _, _) in CASES.items():
            _call(name, make())
    names = {event.key for event in prof.key_averages()}
    assert {f"romni::{name}" for name in CASES} <= names


@needs_cc
def test_ops_compute_what_the_python_entry_points_document() -> None:
    """The entry points pass their tensors through unchanged (pos made contiguous); the blend's second pass writes
    G (1 - w) and no sums."""
    a = _corr_args()
    pos = a["pos"].transpose(1, 2).contiguous().transpose(1, 2)  # same values, other strides
    out = native.corr_lookup(a["flat"], pos, a["first"], a["size"], 2)
    torch.testing.assert_close(out, _call("corr_lookup", a))
    b = _blend_args()
    sums = native.blend_backward(*b.values())
    assert sums.shape == (9,) and sums.dtype == torch.float64
    g = b["g_ref"] + b["g_corr"][:, None] * b["inv"] * b["other"]
    torch.testing.assert_close(b["g_vol"], g * b["weight"][:, None])
    b2 = {**b, "second": True, "g_hid": None}
    assert not native.blend_backward(*b2.values()).any()
    torch.testing.assert_close(b["g_vol"], g - g * b["weight"][:, None])


@pytest.fixture
def no_compiler(monkeypatch: pytest.MonkeyPatch) -> None:
    """A machine without a C compiler: a fresh load cache and a compiler lookup that finds nothing."""
    monkeypatch.setattr(build, "_loaded", {})
    monkeypatch.setattr(build, "_failures", {})
    monkeypatch.setattr(build, "default_compiler", lambda: "/nonexistent/cc")


AVAILABILITY: dict[str, Callable[[], bool]] = {
    "corr": ops.corr_available,
    "volumes": lambda: ops.blend_available(4),
    "smallconv": ops.smallconv_available,
    "winograd": ops.winograd_available,
}


@pytest.mark.parametrize("family", sorted(AVAILABILITY))
def test_without_a_compiler_each_family_is_unavailable_with_one_warning(family: str, no_compiler: None) -> None:
    available = AVAILABILITY[family]
    with pytest.warns(RuntimeWarning) as record:
        assert not available()
    assert len(record) == 1
    message = str(record[0].message)
    assert f"({family}.c)" in message and "using the reference path" in message and "/nonexistent/cc" in message
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning, no second build
        assert not available()


@pytest.mark.parametrize("op", sorted(CASES))
def test_without_a_compiler_the_ops_say_so(op: str, no_compiler: None) -> None:
    with pytest.warns(RuntimeWarning), pytest.raises(
            RuntimeError, match=rf"romni::{op}: the C kernels \({FAMILIES[op]}\.c\) are unavailable here"):
        _call(op, CASES[op][0]())
