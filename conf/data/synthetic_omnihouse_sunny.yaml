# Synthetic stand-in of the fine-tuning set: OmniHouse-like + Sunny-like presets together.
defaults:
  - synthetic
  - _self_
train_sets: [omnihouse, sunny]
test_sets: [omnithings, omnihouse, sunny, cloudy, sunset]
