# Checkpoints only (no progress bar or images): for batch jobs and tests.
defaults:
  - default
  - _self_
progress_bar: null
visualization: null
