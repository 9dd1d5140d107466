# omnihouse (real data): train on its train split, test on all five test splits.
defaults:
  - _real
  - _self_
train_sets: [omnihouse]
