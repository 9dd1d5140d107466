# A search, not a grid: Hydra's Optuna sweeper (pip install -e '.[search]') tunes the learning rate of the main job
# (the synthetic default, C = 8) against the run's `objective` (conf/train.yaml: val/MAE, the mean MAE on the
# validation frames held out of training at the last validation; never a test frame).
#   romni-train -m --config-dir sweeps --config-name lr_search                           # 8 trials, ~3.5 min each
#   romni-train -m --config-dir sweeps --config-name lr_search hydra.sweeper.n_trials=20
# Optuna writes the best rate to ${paths.runs_dir}/lr_search/multirun/<time>/optimization_results.yaml.
defaults:
  - train
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe
  - _self_

task_name: lr_search
group: lr_search
run_name: lr_search-lr${module.lr}
objective: val/MAE
test: false                        # the search reads validation only
trainer:
  max_time: "00:00:03:00"          # per trial: a shorter main job (the rate that wins here, not a final model)
  check_val_every_n_epoch: 2

hydra:
  sweeper:
    direction: minimize
    study_name: lr_search
    n_trials: 8
    n_jobs: 1                      # trials one after the other: each uses every core
    sampler:
      seed: 0
      n_startup_trials: 4          # random trials before the TPE model proposes
    params:
      module.lr: tag(log, interval(2e-4, 5e-3))
