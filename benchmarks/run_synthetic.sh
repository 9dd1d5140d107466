#!/usr/bin/env bash
# Every romni-bench case at the synthetic default size. Usage: benchmarks/run_synthetic.sh [REFERENCE_REPO] [WEIGHTS.pth]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
ref=(); [[ -n "${1:-}" ]] && ref=(--reference-repo "$1")
weights=(); [[ -n "${2:-}" ]] && weights=(--weights "$2")
romni-bench --size synthetic "${ref[@]}" "${weights[@]}" --omp-passive --repeats 5 --stages \
  --cases infer_C4,infer_C8,infer_C32,infer_C64,infer_C4_bf16,infer_C32_bf16,train_step_C4,train_step_C4_keepall,train_step_C4_lowmem,sweep_grid,dataloader,synth_render \
  --backend auto,reference --json "$here/results/synthetic_size_all_cases_cpu.json"
