#!/usr/bin/env bash
# The accelerator rows of BENCHMARKS.md, each under its own time limit, output written as it goes
# (a limit or a crash keeps what was measured). On the device, from the repo root:
#   bash bench/gpu_all.sh $OUT                       # every step (about 35 min: split it over calls)
#   bash bench/gpu_all.sh $OUT inference_7b sim_224  # some steps
# Steps: train_4layers train_frozen inference_7b sim_224 suite_tiny suite_7b
set -u
out=${1:?usage: bench/gpu_all.sh OUT_DIR [STEP ...]}
shift
mkdir -p "$out"
out=$(cd "$out" && pwd)
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.95}
cd "$(dirname "$0")"
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv > "$out/gpu.txt" 2>&1

declare -A LIMIT=([train_4layers]=300 [train_frozen]=300 [inference_7b]=300 [sim_224]=420 [suite_tiny]=300
                  [suite_7b]=600)
declare -A CMD=(
  [train_4layers]="python3 train_step.py --variant=paper --llm_layers=4 --batch=8 --steps=5"
  [train_frozen]="python3 train_step.py --variant=paper --freeze_vision --freeze_llm --batch=8 --steps=5 --no_peak"
  [inference_7b]="python3 inference.py --variant=paper --batches=1,8,64 --iters=10"
  [sim_224]="python3 sim.py --batch_sizes=256,1024,4096 --image_size=224 --steps=5 --out=$out/sim_224.json"
  [suite_tiny]="python3 suite_eval.py --variant=tiny --batch=500"
  [suite_7b]="python3 suite_eval.py --variant=paper --batch=100"
)
steps=("$@")
[ ${#steps[@]} -eq 0 ] && steps=(train_4layers inference_7b sim_224 suite_tiny suite_7b train_frozen)
for name in "${steps[@]}"; do
  [ -n "${CMD[$name]:-}" ] || { echo "unknown step $name (have: ${!CMD[*]})"; exit 2; }
  log="$out/$name.txt"
  echo "== $name (limit ${LIMIT[$name]}s, $(date -u +%FT%TZ)): ${CMD[$name]}" | tee "$log"
  timeout "${LIMIT[$name]}" ${CMD[$name]} 2>&1 | grep -v "Failed to import .*warp" | tee -a "$log"
  echo "== $name exit ${PIPESTATUS[0]} ($(date -u +%FT%TZ))" | tee -a "$log"
done
