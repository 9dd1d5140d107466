# The main job's data (experiment=main, the default): the synthetic default at 1/8 of the urban rig, CPU-sized so
# that enough training steps fit into 6.5 minutes on 2 cores: 96x100 fisheyes -> 32x128 panorama, N = 32.
defaults:
  - synthetic
  - _self_

scale: 0.125
equirect_size: [32, 128]
num_invdepth: 32
max_test_frames: 12          # per test set: bounds the test phase
