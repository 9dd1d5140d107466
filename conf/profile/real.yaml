# @package _global_
# The paper's data and schedule as the experiment / sweep configs set them (no change): the real datasets under
# paths.data_root. The alternative, profile=synthetic, shrinks a run to the CPU-sized synthetic presets.
profile:
  name: real
