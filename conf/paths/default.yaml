# Where things go. Nothing is written into the source tree: runs live under runs_dir, generated data under cache_dir.
# ROMNI_RUNS_DIR / ROMNI_DATA_ROOT / ROMNI_CACHE_DIR set the defaults; any key can be overridden on the command line.
runs_dir: ${oc.env:ROMNI_RUNS_DIR,${oc.env:HOME}/romnistereo/runs}
# Root holding the real datasets as <data_root>/<name>/config.yaml (omnithings, omnihouse, sunny, cloudy, sunset).
data_root: ${oc.env:ROMNI_DATA_ROOT,${oc.env:HOME}/omnidata}
cache_dir: ${oc.env:ROMNI_CACHE_DIR,${oc.env:HOME}/.cache/romnistereo}
# This run's folder (Hydra's output dir): config, checkpoints, logs, metrics.json.
run_dir: ${hydra:runtime.output_dir}
