#!/usr/bin/env bash
# The GPU check (under 8 minutes on one H100): the `cuda` tests, romni-bench for inference C = 4 and 32 and the
# C = 4 training step beside the official network on the same GPU, a 3-minute training run of the main job on the
# GPU, then one summary. Results and logs go to --out. Run from the repository root with the venv active.
set -uo pipefail

usage() {
  cat <<'EOF'
Usage: benchmarks/gpu_check.sh [--reference-repo PATH] [--out DIR] [--train-time DD:HH:MM:SS] [--cpu] [--dry-run]

  --reference-repo PATH  a checkout of HalleyJiang/RomniStereo: romni-bench runs the official network beside
                         ours (without it: ours only, and the summary says so)
  --out DIR              where the logs, bench JSON and the training run go (default: gpu_check_<time> here)
  --train-time T         the training run's trainer.max_time (default 00:00:03:00; --cpu: 00:00:00:20)
  --cpu                  everything that runs without a GPU: the cuda tests (they skip),
                         romni-bench on the CPU at the synthetic size, a 20-second CPU training run (about two
                         minutes in all, rendering the main job's synthetic data on first use aside)
  --dry-run              print the commands, run nothing
  -h, --help             this text

Exit status: 0 when every step passed, 1 when one failed, 2 for bad arguments.
EOF
}

die() { echo "gpu_check.sh: error: $*" >&2; echo "(benchmarks/gpu_check.sh --help for the options)" >&2; exit 2; }

ref="" out="" train_time="" mode="cuda" dry=0
while [[ $# -gt 0 ]]; do
  case "$1" in
    -h|--help) usage; exit 0 ;;
    --reference-repo) [[ $# -ge 2 && "$2" != --* ]] || die "--reference-repo needs a path"; ref="$2"; shift 2 ;;
    --reference-repo=*) ref="${1#*=}"; shift ;;
    --out) [[ $# -ge 2 && "$2" != --* ]] || die "--out needs a folder"; out="$2"; shift 2 ;;
    --out=*) out="${1#*=}"; shift ;;
    --train-time) [[ $# -ge 2 && "$2" != --* ]] || die "--train-time needs DD:HH:MM:SS"; train_time="$2"; shift 2 ;;
    --train-time=*) train_time="${1#*=}"; shift ;;
    --cpu) mode="cpu"; shift ;;
    --dry-run) dry=1; shift ;;
    *) die "unknown argument '$1'" ;;
  esac
done

if [[ -n "$ref" && ! -f "$ref/module/network.py" ]]; then
  die "--reference-repo $ref: no module/network.py there (expected a checkout of HalleyJiang/RomniStereo)"
fi
if [[ -n "$train_time" && ! "$train_time" =~ ^[0-9]{2}:[0-9]{2}:[0-9]{2}:[0-9]{2}$ ]]; then
  die "--train-time $train_time: expected DD:HH:MM:SS, e.g. 00:00:03:00"
fi
out="$(realpath -m "${out:-gpu_check_$(date +%Y-%m-%d_%H-%M-%S)}")"
if [[ -e "$out" && -n "$(ls -A "$out" 2>/dev/null)" ]]; then
  die "--out $out already holds files; name a new folder (the check never overwrites results)"
fi

if [[ "$mode" == cuda ]]; then
  train_time="${train_time:-00:00:03:00}"
  bench_args=(--device cuda --size paper --cases infer_C4,infer_C32,train_step_C4 --repeats 3)
  train_args=(trainer=gpu "trainer.max_time=$train_time")
else
  train_time="${train_time:-00:00:00:20}"
  bench_args=(--device cpu --size synthetic --cases infer_C4,infer_C32,train_step_C4 --repeats 1 --warmup 0
              --iters 2 --no-memory)
  train_args=(trainer=cpu "trainer.max_time=$train_time" test=false)
fi
[[ -n "$ref" ]] && bench_args+=(--reference-repo "$ref")
bench_json="$out/bench_$mode.json"
run_dir="$out/train_run"

tests_cmd=(python -m pytest -q -rs -m cuda tests/test_cuda.py -p no:cacheprovider)
bench_cmd=(romni-bench "${bench_args[@]}" --json "$bench_json")
# An explicit run folder inside --out; ROMNI_CACHE_DIR stays the user's (rendered synthetic data is reused).
train_cmd=(romni-train "${train_args[@]}" "hydra.run.dir=$run_dir")

if [[ "$dry" == 1 ]]; then
  echo "mode: $mode; out: $out"
  printf 'tests:'; printf ' %q' "${tests_cmd[@]}"; echo
  printf 'bench:'; printf ' %q' "${bench_cmd[@]}"; echo
  printf 'train:'; printf ' %q' "${train_cmd[@]}"; echo
  exit 0
fi

if ! python -c "import torch, romnistereo" 2>/dev/null || ! command -v romni-bench >/dev/null; then
  die "python cannot import torch and romnistereo, or romni-bench is not on PATH: activate the project's venv"
fi
if [[ "$mode" == cuda ]] && ! python -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  die "torch sees no CUDA device (torch.cuda.is_available() is False); --cpu checks the script without one"
fi
mkdir -p "$out"
declare -A status seconds
step() {  # step NAME CMD...: run it with its output in $out/NAME.log, record pass/fail and seconds
  local name="$1"; shift
  local start=$SECONDS
  echo "[gpu_check] $name: $*"
  if "$@" >"$out/$name.log" 2>&1; then status[$name]=passed; else status[$name]="FAILED (exit $?)"; fi
  seconds[$name]=$((SECONDS - start))
  echo "[gpu_check] $name: ${status[$name]} in ${seconds[$name]} s (log: $out/$name.log)"
}

step tests "${tests_cmd[@]}"
step bench "${bench_cmd[@]}"
step train "${train_cmd[@]}"

echo
echo "===== gpu_check summary ($mode) ====="
python - "$out" "$bench_json" "$run_dir" "$ref" <<'EOF'
import json, sys
from pathlib import Path

out, bench_json, run_dir, ref = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]), sys.argv[4]
try:
    import torch
    device = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no CUDA device"
    print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, device: {device}")
except Exception as err:  # the summary reports what it can
    print(f"torch: {err}")
log = (out / "tests.log").read_text() if (out / "tests.log").exists() else ""
lines = [l for l in log.splitlines() if l.strip()]
print(f"cuda tests: {lines[-1] if lines else 'no output'}")
if bench_json.exists():
    report = json.loads(bench_json.read_text())
    print(f"romni-bench ({'beside the official network' if ref else 'ours only: no --reference-repo'}):")
    print(f"  {'case':<16}{'ours s':>10}{'ref s':>10}{'speed-up':>10}{'ours MB':>10}{'ref MB':>10}  max |diff|")
    for key, e in report.items():
        def f(k, fmt="{:.4f}"):
            v = e.get(k)
            return fmt.format(v) if isinstance(v, (int, float)) else "-"
        err = f"  error: {str(e['error'])[:80]}" if "error" in e else ""
        print(f"  {key:<16}{f('ours_s'):>10}{f('ref_s'):>10}{f('ratio', '{:.2f}x'):>10}"
              f"{f('ours_peak_mb', '{:.0f}'):>10}{f('ref_peak_mb', '{:.0f}'):>10}  {f('max_abs_diff', '{:.2e}')}{err}")
else:
    print("romni-bench: no report (see bench.log)")
ckpt = run_dir / "checkpoints" / "last.ckpt"
if ckpt.exists():
    import torch
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    print(f"training: {state.get('global_step')} steps, {state.get('epoch')} epochs done; run folder {run_dir}")
else:
    print(f"training: no {ckpt} (see train.log)")
metrics = run_dir / "metrics.json"
if metrics.exists():
    for name, values in json.loads(metrics.read_text()).items():
        shown = ", ".join(f"{k} {v:.4g}" for k, v in values.items() if isinstance(v, (int, float)))
        print(f"  test {name}: {shown}")
EOF
failed=0
for name in tests bench train; do
  echo "$name: ${status[$name]} (${seconds[$name]} s)"
  [[ "${status[$name]}" == passed ]] || failed=1
done
echo "total: ${SECONDS} s"
exit "$failed"
