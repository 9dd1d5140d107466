# Optimisation and loop settings of romnistereo.training.RomniStereoModule (paper / official recipe).
lr: 5.0e-4
weight_decay: 1.0e-5
eps: 1.0e-8
pct_start: 0.01          # one-cycle warm-up fraction, linear anneal, no momentum cycling
schedule_steps: null     # one-cycle length in steps; null = the run's length (the paper's schedule)
loss_gamma: 0.9
train_iters: ${model.iters}
eval_iters: ${model.iters}
nonfinite_loss: raise    # raise | skip
freeze_bn: false
# null: lr is the peak rate at any global batch; sqrt | linear: lr is the rate of the official one frame per step,
# scaled by sqrt(global batch) or the global batch (trainer=ddp_paper sets sqrt; recorded as recipe.scaling)
lr_scaling: null
