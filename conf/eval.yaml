# romni-eval: OmniMVS metrics of a checkpoint, written to ${output_dir}/metrics.json and printed as a table.
#   romni-eval ckpt_path=CKPT data=NAME output_dir=OUT      the test split of every data.test_sets of conf/data/NAME
#   romni-eval ckpt_path=CKPT input_dir=DIR output_dir=OUT   every frame of an OmniMVS-layout folder that has GT
# The panorama size, N and phi follow the checkpoint unless data.equirect_size=[H,W] / data.num_invdepth=N /
# data.phi_deg=PHI are given; model.iters sets the recurrent iterations.
defaults:
  - paths: default
  - hydra: inference
  - data: synthetic
  - _self_            # last: the nulls below replace the data config's sizes (null = the checkpoint's)

task_name: eval
# Our .ckpt, a run folder (its checkpoints/last.ckpt) or an official .pth. Required.
ckpt_path: ???
# An OmniMVS-layout folder to evaluate instead of the data config's test sets (frames with a GT file).
input_dir: null
# Where metrics.json goes; default: this invocation's own folder under ${paths.runs_dir}/eval/.
output_dir: ${hydra:runtime.output_dir}
batch_size: 1
num_workers: 0
# null: CUDA when available, else CPU. Or cpu, cuda, cuda:1 ...
device: null
# Replace an existing ${output_dir}/metrics.json.
overwrite: false
seed: 0               # the data configs reference ${seed} (augmentation only; nothing is augmented here)
model:
  backend: auto       # auto: the accelerations of romnistereo.accel for the device | reference: the plain network
  iters: null         # null: the checkpoint's evaluation iterations
data:
  equirect_size: null # null: the checkpoint's
  num_invdepth: null
  phi_deg: null
  use_rgb: null       # always the checkpoint's (the weights decide the input channels)
