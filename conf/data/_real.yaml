# Shared settings of the real datasets (the paper's): <paths.data_root>/<name>/ in the OmniMVS layout.
_target_: romnistereo.data.datamodule.OmniMVSDataModule
root: ${paths.data_root}
equirect_size: [160, 640]
num_invdepth: 192
phi_deg: 45.0
use_rgb: ${model.use_rgb}
augment: true
# Validation: 0 = on max_val_frames evenly spaced *training* frames (kept in training, unaugmented, logged as
# val/<name>_train/...), so the recipe trains on the whole official train split; > 0 holds that share of the train
# split out of training instead (logged as val/<name>/..., recorded as a recipe deviation). Never test frames.
val_fraction: 0.0
val_mode: every
max_train_frames: null
max_val_frames: 64           # per validation set; 0 = no validation
max_test_frames: null
shared_grids: null           # null: each dataset's own sweep grids; first: the first train set's for every
                             # training frame (the official MultiDataset)
batch_size: 1
num_workers: null
pin_memory: null
cache_dir: ${paths.cache_dir}
seed: ${seed}
test_sets: [omnithings, omnihouse, sunny, cloudy, sunset]
