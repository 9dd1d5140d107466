# Fine-tuning set of the paper: OmniHouse + Sunny train splits together; tested on all five.
defaults:
  - _real
  - _self_
train_sets: [omnihouse, sunny]
val_mode: tail
