# Synthetic stand-in of the fine-tuning set: OmniHouse-like + Sunny-like presets together, at the 1/8 size of
# synthetic_main (the size experiment=synthetic_pretrain trains at).
defaults:
  - synthetic_main
  - _self_
train_sets: [omnihouse, sunny]
test_sets: [omnithings, omnihouse, sunny, cloudy, sunset]
