"""Property-based tests (hypothesis): the config parser and the OCam model over random valid calibrations,
and a fuzz pass over the image and GT readers with corrupted files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import tifffile
import torch
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from romnistereo.formats import DataFileError, read_image, read_invdepth, write_image, write_invdepth
from romnistereo.geometry import ConfigError, OcamCamera, load_rig, parse_rig

from conftest import tiny_rig

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@st.composite
def calibrations(draw: st.DrawFn) -> OcamCamera:
    """A random but physically valid OCam camera: a monotonic lens of 180-240 deg FoV, a mild affine part."""
    h = draw(st.integers(40, 400))
    w = draw(st.integers(40, 400))
    fov = draw(st.floats(180.0, 240.0))
    # Equidistant-ish direct polynomial z(rho) = a0 + a2 rho^2 (+ small a3), a0 < 0: the classic OCam shape.
    a0 = -draw(st.floats(0.2, 0.5)) * min(h, w)
    a2 = draw(st.floats(0.5, 2.0)) / abs(a0)
    a3 = draw(st.floats(0.0, 0.05)) * a2 / min(h, w)  # non-negative: z(rho) stays monotonic
    c = 1.0 + draw(st.floats(-0.01, 0.01))
    d = draw(st.floats(-0.01, 0.01))
    e = draw(st.floats(-0.01, 0.01))
    center = (h / 2 + draw(st.floats(-3, 3)), w / 2 + draw(st.floats(-3, 3)))
    cam = OcamCamera(1, (a0, 0.0, a2, a3), (1.0,), center, (c, d, e), (h, w), fov, (0.0,) * 6)
    # Fit inv_poly to the direct one as the calibration toolbox does (least squares in theta).
    rho = np.linspace(0, 0.75 * math.hypot(h, w), 2000)
    z = a0 + a2 * rho**2 + a3 * rho**3
    theta = np.arctan2(z, rho)  # angle from the image plane, as inv_poly's argument
    # Fit over the lens' FoV (plus a margin), as a calibration toolbox fits over the imaged circle.
    ok = theta <= math.radians(fov / 2 + 5) - math.pi / 2
    coeffs = np.polynomial.polynomial.polyfit(theta[ok], rho[ok], 10)
    return OcamCamera(1, cam.poly, tuple(float(x) for x in coeffs), center, (c, d, e), (h, w), fov, (0.0,) * 6)


@FAST
@given(calibrations(), st.integers(0, 2**31 - 1))
def test_ocam_round_trip_over_random_calibrations(cam: OcamCamera, seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    pix = torch.rand(200, 2, generator=gen, dtype=torch.float64) * torch.tensor([cam.width - 1, cam.height - 1],
                                                                                  dtype=torch.float64)
    rays, valid = cam.pixel_to_ray(pix)
    if not bool(valid.any()):
        return
    assert torch.allclose(rays[valid].norm(dim=-1), torch.ones(int(valid.sum()), dtype=torch.float64))
    back, back_valid = cam.ray_to_pixel(rays[valid])
    assert bool(back_valid.all())
    assert float((back - pix[valid]).norm(dim=-1).max()) < 1e-3


def _config_document() -> dict:
    doc = tiny_rig().to_config()
    doc["dataset"].update({"start": 1, "step": 1, "end": 2})
    return doc


@FAST
@given(st.data())
def test_config_parser_round_trips_and_rejects_damage(tmp_path: Path, data: st.DataObject) -> None:
    doc = _config_document()
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(doc))
    assert [c.to_config() for c in load_rig(path).cameras] == [c.to_config() for c in tiny_rig().cameras]
    # Damage one required key of one camera: remove it, or replace its value by a wrong type or length.
    cam = data.draw(st.integers(0, 3))
    key = data.draw(st.sampled_from(["poly", "inv_poly", "center", "affine", "image_size", "pose", "max_fov"]))
    how = data.draw(st.sampled_from(["remove", "string", "short"]))
    entry = doc["cameras"][cam]
    if how == "remove":
        del entry[key]
    elif how == "string":
        entry[key] = "oops"
    else:
        if not isinstance(entry[key], list) or key in ("poly", "inv_poly"):
            entry[key] = []  # an empty polynomial or a list where a number goes
        else:
            entry[key] = entry[key][:-1]
    with pytest.raises(ConfigError) as err:
        parse_rig(doc, path)
    assert f"cameras[{cam}]" in str(err.value) or "cameras" in str(err.value)
    assert str(path) in str(err.value)


def corrupt(path: Path, junk: bytes, pos: int, how: str) -> None:
    """Damage a file in place: truncate it at ``pos``, overwrite bytes at ``pos`` with ``junk``, or replace it."""
    raw = bytearray(path.read_bytes())
    if how == "truncate":
        raw = raw[: pos % len(raw)]
    elif how == "flip":
        i = pos % len(raw)
        raw[i : i + len(junk)] = junk
    else:
        raw = bytearray(junk)
    path.write_bytes(bytes(raw))


@FAST
@given(st.binary(max_size=64), st.integers(0, 10_000), st.sampled_from(["truncate", "flip", "garbage"]))
def test_fuzz_image_reader(tmp_path: Path, junk: bytes, pos: int, how: str) -> None:
    path = tmp_path / "img.png"
    write_image(path, np.random.default_rng(0).integers(0, 256, (20, 24, 3), dtype=np.uint8))
    corrupt(path, junk, pos, how)
    # Either a clean read of the expected size, or a DataFileError naming the file; never another exception.
    try:
        img = read_image(path, expected_size=(20, 24))
    except DataFileError as err:
        assert str(path) in str(err)
    else:
        assert img.shape[:2] == (20, 24) and img.dtype == np.uint8


@FAST
@given(st.binary(max_size=64), st.integers(0, 100_000), st.sampled_from(["truncate", "flip", "garbage"]))
def test_fuzz_gt_reader(tmp_path: Path, junk: bytes, pos: int, how: str) -> None:
    path = tmp_path / "gt.tiff"
    write_invdepth(path, np.random.default_rng(0).uniform(0, 2, (16, 32)).astype(np.float32))
    corrupt(path, junk, pos, how)
    try:
        inv = read_invdepth(path)
    except DataFileError as err:
        assert str(path) in str(err)
    else:
        assert inv.ndim == 2 and inv.dtype == np.float32


def test_gt_reader_rejects_a_header_that_declares_a_huge_page(tmp_path: Path) -> None:
    """A corrupt TIFF header declaring a page of many gigabytes is a DataFileError naming the file, not an
    allocation (this file's header, from the fuzz test above, declares 3758096392 x 16 x 3: 180 GB)."""
    path = tmp_path / "gt.tiff"
    write_invdepth(path, np.zeros((16, 32), np.float32))
    with tifffile.TiffFile(path) as tif:
        offset = tif.pages[0].tags["ImageLength"].valueoffset
    raw = bytearray(path.read_bytes())
    raw[offset : offset + 4] = (3_758_096_392).to_bytes(4, "little")
    path.write_bytes(bytes(raw))
    with pytest.raises(DataFileError, match=r"gt\.tiff: a page declares shape \(3758096392, .*corrupt header"):
        read_invdepth(path)
