# @package _global_
# The main job, `romni-train` with no arguments: the full model on the synthetic OmniThings default, on the CPU,
# within 10 minutes on 2 cores (rendering the synthetic sets on first use included), then tested on the
# synthetic OmniThings, OmniHouse and Sunny test sets. Any other experiment= replaces this one.
task_name: train
module:
  lr: 2.0e-3                 # a short CPU budget learns faster at a higher peak rate than the paper's 5e-4
trainer:
  max_epochs: 8
  max_time: "00:00:07:00"    # guard: stop training in time for the test phase on a slower machine
  val_check_interval: null
  check_val_every_n_epoch: 2
data:
  max_test_frames: 12        # per test set: bounds the test phase (~1 s a frame on 2 idle cores)
