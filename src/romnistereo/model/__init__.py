"""The RomniStereo network, one component per module (RAFT-Stereo ``core/`` layout)."""

from romnistereo.model.context import AdaptiveContext, ContextModule, ZeroContext, sample_depth_linear
from romnistereo.model.corr import CorrPyramid, correlation
from romnistereo.model.cost_volume import CostVolume
from romnistereo.model.extractor import ConvBNReLU, UnaryExtractor
from romnistereo.model.generators import AllWeighting, Interleaving, OppositeAdaptive, PointwiseMLP, VolumeGenerator
from romnistereo.model.loss import sequence_loss
from romnistereo.model.official import (
    CheckpointMismatchError,
    build_model_from_checkpoint,
    load_official_weights,
    load_state_dict_checked,
    model_kwargs_from_net_opts,
    net_opts_from_model,
    official_to_ours,
    ours_to_official,
    read_official_checkpoint,
    save_official_checkpoint,
)
from romnistereo.model.romnistereo import RomniStereo
from romnistereo.model.sweep import spherical_sweep
from romnistereo.model.update import ConvGRU, DepthHead, MotionEncoder, PanoConv2d, UpdateBlock
from romnistereo.model.upsample import convex_upsample

__all__ = [
    "AdaptiveContext",
    "AllWeighting",
    "CheckpointMismatchError",
    "ContextModule",
    "ConvBNReLU",
    "ConvGRU",
    "CorrPyramid",
    "CostVolume",
    "DepthHead",
    "Interleaving",
    "MotionEncoder",
    "OppositeAdaptive",
    "PanoConv2d",
    "PointwiseMLP",
    "RomniStereo",
    "UnaryExtractor",
    "UpdateBlock",
    "VolumeGenerator",
    "ZeroContext",
    "build_model_from_checkpoint",
    "convex_upsample",
    "correlation",
    "load_official_weights",
    "load_state_dict_checked",
    "model_kwargs_from_net_opts",
    "net_opts_from_model",
    "official_to_ours",
    "ours_to_official",
    "read_official_checkpoint",
    "sample_depth_linear",
    "save_official_checkpoint",
    "sequence_loss",
    "spherical_sweep",
]
