defaults:
  - default
accelerator: gpu
devices: 1
precision: 32-true   # set by the top-level precision key (fp32 | bf16 | fp16-mixed), not here
