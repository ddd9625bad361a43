#!/usr/bin/env bash
# The accelerator rows of BENCHMARKS.md, each under its own time limit, output written as it goes
# (a limit or a crash keeps what was measured). On the device, from the repo root:
#   bash bench/gpu_all.sh $OUT                       # every step (about 35 min: split it over calls)
#   bash bench/gpu_all.sh $OUT inference sim_224     # some steps
# Steps: inference train_4layers vlm_peer sim_224 sim_panda panda_split train_components train_frozen suite_tiny suite_7b (each <= 10 min)
set -u
out=${1:?usage: bench/gpu_all.sh OUT_DIR [STEP ...]}
shift
mkdir -p "$out"
out=$(cd "$out" && pwd)
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.95}
cd "$(dirname "$0")"
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv > "$out/gpu.txt" 2>&1

declare -A LIMIT=([inference]=560 [train_4layers]=560 [vlm_peer]=570 [train_components]=290 [train_frozen]=290
                  [sim_224]=590 [sim_panda]=560 [panda_split]=480 [suite_tiny]=300 [suite_7b]=600)
declare -A CMD=(
  [inference]="python3 inference.py --variant=paper --batches=1,8 --components --budget_s=480 --iters=20"
  [train_4layers]="python3 train_step.py --variant=paper --llm_layers=4 --batch=32 --steps=5 --budget_s=450 --peak --profile_dir=$out/trace --variants=base,model.vlm.remat_policy=dots_with_no_batch_dims_saveable,model.attention=xla,model.vlm.remat=False"
  [vlm_peer]="python3 vlm_peer.py --variant=paper --batches=1,8 --train_layers=4 --budget_s=520"
  [train_components]="python3 train_components.py --variant=paper --llm_layers=4 --batch=32 --budget_s=240"
  [train_frozen]="python3 train_step.py --variant=paper --freeze_vision --freeze_llm --batch=8 --steps=5 --budget_s=240 --variants=base,model.vlm.remat=False"
  [sim_224]="python3 sim.py --batch_sizes=256,1024,4096 --image_size=224 --steps=5 --repeats=3 --old_caster --clutter=120 --clutter_batch_sizes=1024 --sweep=16:8:256,8:4:256,16:4:512 --sweep_batch=1024 --out=$out/sim_224.json"
  [sim_panda]="python3 sim.py --batch_sizes=1024,4096 --image_size=224 --steps=5 --repeats=2 --robots=hand,panda --out=$out/sim_panda.json"
  [panda_split]="python3 panda_step_split.py --worlds=64,256 --cones=pyramidal --profile_dir=$out/panda_trace --out=$out/panda_split.json"
  [suite_tiny]="python3 suite_eval.py --variant=tiny --batch=500"
  [suite_7b]="python3 suite_eval.py --variant=paper --batch=100"
)
steps=("$@")
[ ${#steps[@]} -eq 0 ] && steps=(inference train_4layers vlm_peer sim_224 sim_panda panda_split train_components train_frozen suite_tiny suite_7b)
for name in "${steps[@]}"; do
  [ -n "${CMD[$name]:-}" ] || { echo "unknown step $name (have: ${!CMD[*]})"; exit 2; }
  log="$out/$name.txt"
  echo "== $name (limit ${LIMIT[$name]}s, $(date -u +%FT%TZ)): ${CMD[$name]}" | tee "$log"
  timeout "${LIMIT[$name]}" ${CMD[$name]} 2>&1 | grep -v "Failed to import .*warp" | tee -a "$log"
  echo "== $name exit ${PIPESTATUS[0]} ($(date -u +%FT%TZ))" | tee -a "$log"
done
