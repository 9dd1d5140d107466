"""The on-disk format of an OmniMVS-layout dataset folder, shared by its reader (:mod:`romnistereo.data`) and its
writer (:mod:`romnistereo.synth`): the folder layout, fisheye PNGs, two-page ground-truth TIFFs.

Layout (the official OmniMVS / RomniStereo loaders' one)::

    DIR/config.yaml                 rig and ``dataset`` keys (:mod:`romnistereo.geometry.rig`)
    DIR/cam1 .. cam4/%05d.png       fisheye images (``dataset.img_fmt``, camera 1..4 and frame)
    DIR/omnidepth_gt_<W>/%05d.tiff  ground truth: a uint8 RGB thumbnail page, then the float32 [W/2, W] inverse depth

Every reader raises :class:`DataFileError` naming the file and what to do, never returns ``None``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import tifffile

from romnistereo.atomic import atomic_write


#: The calibration and layout file of a dataset folder.
CONFIG_FILE = "config.yaml"
#: ``dataset.img_fmt`` of the folders romni-synth writes (camera 1..4, frame).
IMG_FMT = "cam%d/%05d.png"
#: The ground-truth folder of panorama width W, and the GT file of (W, frame) read when a config names none.
GT_DIR_FMT = "omnidepth_gt_%d"
DEFAULT_GT_FMT = GT_DIR_FMT + "/%05d.tiff"
#: The fisheye masks (camera 1..4): uint8 grey, 255 outside the field of view (a camera's ``invalid_mask``).
MASK_FMT = "mask%d.png"


class DataFileError(OSError):
    """A dataset file that is missing, unreadable or of the wrong shape; the message names the file."""


def read_image(path: str | Path, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read a fisheye image as stored: [H, W] uint8 for grey files, [H, W, 3] uint8 RGB for colour ones.

    Args:
        path: image file (PNG, JPEG, ...).
        expected_size: ``(height, width)`` of the calibration; a different size is an error.
    """
    path = Path(path)
    if not path.is_file():
        raise DataFileError(f"{path}: image not found; check the dataset folder and 'dataset.img_fmt' in its config.yaml")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise DataFileError(f"{path}: not a readable image (corrupt or truncated?); re-extract or regenerate it")
    if img.dtype != np.uint8:
        raise DataFileError(f"{path}: expected an 8-bit image, got {img.dtype}")
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
        elif img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        elif img.shape[2] == 1:
            img = img[..., 0]
        else:
            raise DataFileError(f"{path}: unsupported channel count {img.shape[2]}")
    if expected_size is not None and tuple(img.shape[:2]) != tuple(expected_size):
        raise DataFileError(
            f"{path}: image is {img.shape[0]}x{img.shape[1]} (HxW) but the calibration's image_size is "
            f"{expected_size[0]}x{expected_size[1]}; the images and config.yaml do not belong together"
        )
    return img


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Write [H, W] grey or [H, W, 3] RGB uint8 as PNG (atomically: a partial file never has the final name)."""
    path = Path(path)
    arr = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(path.suffix or ".png", arr)
    if not ok:
        raise DataFileError(f"{path}: OpenCV could not encode the image")
    with atomic_write(path) as tmp:
        tmp.write_bytes(buf.tobytes())


#: A TIFF page may decode to at most this many times its file's size (or to MAX_TIFF_PAGE_FLOOR bytes, whichever is
#: more): a corrupt header can declare a page of many gigabytes, which must be an error, not an allocation.
MAX_TIFF_DECODE_RATIO = 256
MAX_TIFF_PAGE_FLOOR = 256 * 2**20


def _page_bytes(page: tifffile.TiffPage) -> int:
    """The bytes a page declares it decodes to (from its tags, without reading its data)."""
    return int(np.prod(page.shape, dtype=np.float64)) * (np.dtype(page.dtype).itemsize if page.dtype else 1)


def read_invdepth(path: str | Path) -> np.ndarray:
    """Read a ground-truth inverse-depth map (1/m) as [H, W] float32.

    The official tools write two pages, a uint8 RGB thumbnail then the float32 map; a single float page is read too.
    """
    path = Path(path)
    if not path.is_file():
        raise DataFileError(f"{path}: ground-truth file not found; is this frame in the dataset's GT folder?")
    limit = max(MAX_TIFF_DECODE_RATIO * path.stat().st_size, MAX_TIFF_PAGE_FLOOR)
    try:
        with tifffile.TiffFile(path) as tif:
            declared = [(_page_bytes(p), p.shape) for p in tif.pages]
            if all(size <= limit for size, _ in declared):
                pages = [p.asarray() for p in tif.pages]
    except Exception as err:  # tifffile raises many types for corrupt files
        raise DataFileError(f"{path}: not a readable TIFF ({type(err).__name__}: {err}); regenerate or re-extract it") from err
    for size, shape in declared:
        if size > limit:
            raise DataFileError(f"{path}: a page declares shape {tuple(shape)} ({size / 2**20:.0f} MB decoded) in a "
                                f"file of {path.stat().st_size} bytes: a corrupt header; regenerate or re-extract it")
    floats = [p for p in pages if np.issubdtype(p.dtype, np.floating)]
    if not floats:
        raise DataFileError(f"{path}: no floating-point page (found {[str(p.dtype) for p in pages]}); not an inverse-depth map")
    arr = np.squeeze(floats[0]).astype(np.float32, copy=False)
    if arr.ndim != 2:
        raise DataFileError(f"{path}: inverse-depth page has shape {arr.shape}, expected [H, W]")
    return arr


def invdepth_thumbnail(invdepth: np.ndarray, max_invdepth: float) -> np.ndarray:
    """[H/2, W/2, 3] uint8 RGB colour-mapped preview of an inverse-depth map (near = bright)."""
    scaled = np.clip(np.nan_to_num(invdepth, nan=0.0, posinf=0.0, neginf=0.0) / max(max_invdepth, 1e-12), 0.0, 1.0)
    grey = (scaled * 255.0 + 0.5).astype(np.uint8)
    colour = cv2.cvtColor(cv2.applyColorMap(grey, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    h, w = invdepth.shape
    return cv2.resize(colour, (max(w // 2, 1), max(h // 2, 1)), interpolation=cv2.INTER_AREA)


def write_invdepth(path: str | Path, invdepth: np.ndarray, thumbnail: np.ndarray | None = None) -> None:
    """Write an inverse-depth map (1/m) as the official tools do: page 1 a uint8 RGB thumbnail, page 2 float32.

    The thumbnail defaults to :func:`invdepth_thumbnail`. The file appears atomically under its final name.
    """
    path = Path(path)
    inv = np.ascontiguousarray(invdepth, dtype=np.float32)
    if thumbnail is None:
        finite = inv[np.isfinite(inv)]
        thumbnail = invdepth_thumbnail(inv, float(finite.max()) if finite.size else 1.0)
    with atomic_write(path) as tmp, tifffile.TiffWriter(tmp) as tif:
        tif.write(np.ascontiguousarray(thumbnail, dtype=np.uint8), photometric="rgb")
        tif.write(inv, photometric="minisblack", compression="zlib")
