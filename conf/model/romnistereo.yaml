# The RomniStereo network (romnistereo.model.RomniStereo); romnistereo.training.network.build_network(cfg.model) builds it and reads model.backend and model.recompute (applied from outside the network).
# Paper ablation rows (Table III), as command-line overrides of this default (= row 5, the full model):
#   1 opposite interleaving:  model/volume_generator=interleaving
#   2 all-weighting:          model/volume_generator=all_weighting
#   3 w/o grid embedding:     model.volume_generator.grid_embedding=false
#   4 w/o adaptive context:   model/context=zero
defaults:
  - volume_generator: opposite_adaptive
  - context: adaptive
  - _self_

_target_: romnistereo.model.RomniStereo
base_channel: 4              # C: 4, 8, 32, 64 in the paper
use_rgb: false
encoder_downsample_twice: false
encoder_centred_init: false   # true: the extractor's last kernel starts at zero mean per channel (not the official init)
num_downsample: 1            # the recurrent estimate is at 1/2^k of the output panorama
# N, inverse-depth samples of the full sweep; taken from the data config so that both always agree.
num_invdepth: ${data.num_invdepth}  # N follows the data (192 in the paper)
corr_levels: 4
corr_radius: 4
iters: 12                    # recurrent iterations (train and eval in the paper)
mixed_precision: false       # CUDA fp16 autocast as the official code; no effect on CPU. romni-train: set by precision=
precision: fp32              # fp32 | bf16 (autocast convs/matmuls to bfloat16, CPU or CUDA; fast only with bf16 units). romni-train: set by precision=
zero_beyond_last_plane: true # official context lookup quirk (zeros at/after the last plane); false = clamped
seam_padding: zeros          # zeros (official) | circular (wrap the panorama's left/right seam)
recompute: light             # training memory: none | light | cheap | all (what the backward pass recomputes; same gradients; light's memory and speed: BENCHMARKS.md)
backend: auto               # auto: apply every acceleration of romnistereo.accel that supports the device and dtype | reference: the plain network of romnistereo.model
