# Shared settings of the real datasets (the paper's): <paths.data_root>/<name>/ in the OmniMVS layout.
_target_: romnistereo.data.datamodule.OmniMVSDataModule
root: ${paths.data_root}
equirect_size: [160, 640]
num_invdepth: 192
phi_deg: 45.0
use_rgb: ${model.use_rgb}
augment: true
val_fraction: 0.05
val_mode: every
max_train_frames: null
max_val_frames: 64
max_test_frames: null
batch_size: 1
num_workers: null
pin_memory: null
cache_dir: ${paths.cache_dir}
seed: ${seed}
test_sets: [omnithings, omnihouse, sunny, cloudy, sunset]
