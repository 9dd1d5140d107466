# romni-predict: per frame <F>_invdepth.tiff (float32 1/m), <F>_invdepth.png, <F>_pano.png, <F>.ply in output_dir.
#   romni-predict ckpt_path=CKPT input_dir=DIR [frames=[1,2]] output_dir=OUT
# Any OmniMVS-layout folder (its own config.yaml calibration; no GT needed). The panorama size, N and phi follow
# the checkpoint unless data.equirect_size=[H,W] / data.num_invdepth=N / data.phi_deg=PHI are given.
defaults:
  - paths: default
  - hydra: inference
  - _self_

task_name: predict
# Our .ckpt, a run folder (its checkpoints/last.ckpt) or an official .pth. Required.
ckpt_path: ???
# The OmniMVS-layout folder (config.yaml, cam1..cam4). Required.
input_dir: ???
# Frame numbers (frames=[1,2] or frames=3); null: the config's dataset.start..end.
frames: null
# Where the files go; default: this invocation's own folder under ${paths.runs_dir}/predict/.
output_dir: ${hydra:runtime.output_dir}
batch_size: 1
num_workers: 0
device: null          # null: CUDA when available, else CPU
overwrite: false      # replace existing output files
max_depth: 50.0       # point-cloud points nearer than this (m), as the official writePointCloud
model:
  backend: auto       # auto: the accelerations of romnistereo.accel for the device | reference: the plain network
  iters: null         # null: the checkpoint's evaluation iterations
data:
  equirect_size: null # null: the checkpoint's (160x640 for official .pth)
  num_invdepth: null  # null: the checkpoint's (net_opts num_invdepth or 192 for official .pth)
  phi_deg: null
