"""Synthetic OmniMVS-layout datasets: analytic scenes ray-cast exactly through the calibrated fisheye rig.

* :mod:`~romnistereo.synth.scenes`: primitives, scene descriptions and the five presets;
* :mod:`~romnistereo.synth.textures`: solid (view-independent) textures, lighting and sky;
* :mod:`~romnistereo.synth.render`: tiled ray casting of the fisheye images and the ground-truth panorama;
* :mod:`~romnistereo.synth.generate`: the dataset folder (:func:`generate_dataset`, the API the CLI calls) and
  :class:`PresetRenderer`, what the synthetic DataModule renders with;
* :mod:`~romnistereo.synth.cli`: ``romni-synth``.
"""

from romnistereo.synth.generate import (
    DEFAULT_SCALE,
    GENERATOR_VERSION,
    GenerationResult,
    OutputDirError,
    PresetRenderer,
    default_gt_width,
    generate_dataset,
    load_calibration,
    read_synthetic_meta,
    split_frames,
)
from romnistereo.synth.render import RenderedFrame, RigRenderer
from romnistereo.synth.scenes import PRESETS, Preset, Scene, make_scene

__all__ = [
    "DEFAULT_SCALE",
    "GENERATOR_VERSION",
    "PRESETS",
    "GenerationResult",
    "OutputDirError",
    "Preset",
    "PresetRenderer",
    "RenderedFrame",
    "RigRenderer",
    "Scene",
    "default_gt_width",
    "generate_dataset",
    "load_calibration",
    "make_scene",
    "read_synthetic_meta",
    "split_frames",
]
