# The embedded default: synthetic OmniThings-like scenes through the real urban rig at 1/4 size, rendered on
# first use into ${paths.cache_dir}/synthetic and reused. CPU-sized: 192x200 fisheyes -> 64x256 panorama, N=64.
_target_: romnistereo.data.datamodule.SyntheticDataModule
renderer:                    # renders a preset missing from the cache: romni-synth's generator
  _target_: romnistereo.synth.PresetRenderer
train_sets: [omnithings]
test_sets: [omnithings, omnihouse, sunny]
frames: 96
scale: 0.25
gt_width: null               # = equirect_size[1]
synth_seed: 0
equirect_size: [64, 256]
num_invdepth: 64
phi_deg: 45.0
use_rgb: ${model.use_rgb}
augment: true
# Validation on a held-out 10 % of the generated train split (removed from training; val/<name>/... metrics):
# generated data has no paper recipe to keep whole. val_fraction=0 validates on training frames instead.
val_fraction: 0.1
val_mode: every
max_train_frames: null
max_val_frames: 8            # per validation set; 0 = no validation
shared_grids: null           # or first: every training frame swept with the first train set's grids
max_test_frames: null
batch_size: 1
num_workers: null
pin_memory: null
cache_dir: ${paths.cache_dir}
seed: ${seed}
