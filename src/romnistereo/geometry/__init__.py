"""Rig geometry: the OCam fisheye model, the four-camera rig and the spherical sweep grids."""

from romnistereo.geometry.ocam import OcamCamera
from romnistereo.geometry.rig import CAMERA_NAMES, ConfigError, Rig, load_rig, parse_rig
from romnistereo.geometry.sweep import (
    DEFAULT_MAX_DEPTH,
    OUTSIDE_FOV,
    InvDepthScale,
    SweepSpec,
    build_sweep_grids,
    invdepths,
    load_or_build_sweep_grids,
    spherical_rays,
)
from romnistereo.geometry.transforms import RigidTransform, rotvec_to_matrix

__all__ = [
    "CAMERA_NAMES",
    "DEFAULT_MAX_DEPTH",
    "OUTSIDE_FOV",
    "ConfigError",
    "InvDepthScale",
    "OcamCamera",
    "Rig",
    "RigidTransform",
    "SweepSpec",
    "build_sweep_grids",
    "invdepths",
    "load_or_build_sweep_grids",
    "load_rig",
    "parse_rig",
    "rotvec_to_matrix",
    "spherical_rays",
]
