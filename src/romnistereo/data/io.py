"""The dataset file readers and writers as the data layer's modules import them; defined in
:mod:`romnistereo.formats`, the one module that the data loaders and the synthetic renderer share."""

from romnistereo.formats import (
    MAX_TIFF_DECODE_RATIO,
    MAX_TIFF_PAGE_FLOOR,
    DataFileError,
    invdepth_thumbnail,
    read_image,
    read_invdepth,
    write_image,
    write_invdepth,
)

__all__ = [
    "MAX_TIFF_DECODE_RATIO",
    "MAX_TIFF_PAGE_FLOOR",
    "DataFileError",
    "invdepth_thumbnail",
    "read_image",
    "read_invdepth",
    "write_image",
    "write_invdepth",
]
