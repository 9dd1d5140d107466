# The jobs of a romni-study plan (resume / extend a study): romni-study sets the plan; the sweep file's params merge
# in unused (the plan holds the cells chosen from them).
_target_: hydra_plugins.romnistereo_study.sweeper.RomniStudySweeper
plan: null
max_batch_size: null
params: {}
