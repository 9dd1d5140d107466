#!/usr/bin/env bash
# The paper size (4 x 768x800 -> 160x640, N = 192, 12 iterations, batch 1). ~30 min on 2 cores with the reference.
# Usage: benchmarks/run_paper.sh [REFERENCE_REPO] [WEIGHTS.pth]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
ref=(); [[ -n "${1:-}" ]] && ref=(--reference-repo "$1")
weights=(); [[ -n "${2:-}" ]] && weights=(--weights "$2")
romni-bench --size paper "${ref[@]}" "${weights[@]}" --omp-passive --repeats 3 --stages \
  --cases infer_C4,infer_C8,infer_C32,infer_C4_bf16,train_step_C4,train_step_C4_keepall,train_step_C4_lowmem,sweep_grid,dataloader \
  --backend auto,reference --json "$here/results/paper_size_all_cases_cpu.json"
# Slow on CPUs without bf16 units (oneDNN emulates bf16 at ~3 GFLOP/s): one repeat.
romni-bench --size paper "${ref[@]}" --omp-passive --repeats 1 --cases infer_C64,infer_C32_bf16 \
  --json "$here/results/paper_size_slow_cases_cpu.json"
