defaults:
  - default
accelerator: gpu
devices: 1
precision: 32-true   # bf16-mixed / 16-mixed on request
