#!/usr/bin/env bash
# One-GPU check of both twins, under 8 minutes on a CUDA machine with `pip install -e .` done
# (jax[cuda] and a CUDA torch installed in place of the CPU wheels):
#   1. pmjax and pmtorch train steps on the GPU (tiny preset, 8 synthetic scenes), float32 and
#      with the frozen block in bfloat16 (llm.compute_dtype=bfloat16)
#   2. parity check with JAX on the GPU (pmtorch's side of parity runs on the CPU), then the same
#      check with JAX on the CPU: the two reports are compared row by row
#   3. the bench JSON of both twins (pmjax bench / pmtorch bench) and the loader bench
# Everything lands in $OUT (default runs/accelerator_check); the last line says PASS or FAIL.
#
#   scripts/accelerator_check.sh            on the GPU machine
#   scripts/accelerator_check.sh --cpu      dry run on a CPU machine (DRY_RUN=1 is the same):
#                                           every step, JAX on the CPU, pmtorch --device cpu
set -uo pipefail

DRY=${DRY_RUN:-0}
[[ "${1:-}" == "--cpu" ]] && DRY=1
OUT=${OUT:-runs/accelerator_check}
mkdir -p "$OUT"
LOG="$OUT/check.log"
: > "$LOG"
FAIL=0

if [[ "$DRY" == 1 ]]; then
  export JAX_PLATFORMS=cpu
  TDEV=cpu
  STEPS=2
  SCALE=${LIMIT_SCALE:-5}  # XLA compiles minutes per step on a small CPU: longer limits
else
  TDEV=cuda
  STEPS=8
  SCALE=${LIMIT_SCALE:-1}
fi

step() {  # step NAME SECONDS CMD...: runs CMD with a time limit, logs, records failure
  local name=$1 limit=$(($2 * SCALE))
  shift 2
  local t0=$SECONDS
  echo "== $name: $*" | tee -a "$LOG"
  if timeout "$limit" "$@" >>"$LOG" 2>&1; then
    echo "   ok ($((SECONDS - t0)) s)" | tee -a "$LOG"
  else
    echo "   FAILED (exit $?, $((SECONDS - t0)) s; see $LOG)" | tee -a "$LOG"
    FAIL=1
  fi
}

python - >>"$LOG" 2>&1 <<'EOF'
import jax, torch
print("jax", jax.__version__, jax.devices())
print("torch", torch.__version__, "cuda", torch.cuda.is_available(),
      torch.cuda.get_device_name(0) if torch.cuda.is_available() else "")
EOF
if [[ "$DRY" != 1 ]]; then
  python -c "import jax, sys; sys.exit(jax.default_backend() != 'gpu')" ||
    { echo "FAIL: JAX sees no GPU (install jax[cuda12]); --cpu for a dry run" | tee -a "$LOG"; exit 1; }
  python -c "import torch, sys; sys.exit(not torch.cuda.is_available())" ||
    { echo "FAIL: torch sees no CUDA device; --cpu for a dry run" | tee -a "$LOG"; exit 1; }
fi

TRAIN_SET=(--set "train.max_steps=$STEPS" --set train.epochs=1 --set train.eval_every_epochs=1
           --set eval.plot_scenes=0)
for dtype in float32 bfloat16; do
  step "pmjax train ($dtype)" 240 pmjax train --config tiny --synthetic 8 --quiet \
    --out "$OUT/jax_$dtype" --overwrite "${TRAIN_SET[@]}" --set "llm.compute_dtype=$dtype"
  step "pmtorch train ($dtype)" 180 pmtorch train --config tiny --synthetic 8 --quiet \
    --device "$TDEV" --out "$OUT/torch_$dtype" --overwrite "${TRAIN_SET[@]}" \
    --set "llm.compute_dtype=$dtype"
done

step "parity check (JAX on $([[ $DRY == 1 ]] && echo cpu || echo gpu))" 150 \
  parity check --config tiny --precision float32 --json "$OUT/parity_accel.json"
step "parity check (JAX on cpu)" 150 env JAX_PLATFORMS=cpu \
  parity check --config tiny --precision float32 --json "$OUT/parity_cpu.json"
step "parity: accelerator rows vs cpu rows" 30 python - "$OUT/parity_accel.json" \
  "$OUT/parity_cpu.json" <<'EOF'
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:3])
print("accelerator ok:", a.get("ok"), " cpu ok:", b.get("ok"))
sys.exit(0 if a.get("ok") and b.get("ok") else 1)
EOF

step "pmjax bench" 150 pmjax bench --config tiny --steps 5 --synthetic 8 --json "$OUT/bench_jax.json"
step "pmtorch bench" 120 pmtorch bench --config tiny --steps 5 --synthetic 8 \
  --json "$OUT/bench_torch.json"
step "loader bench" 120 pmcore bench loader --data "$OUT/jax_float32/data/processed" \
  --config tiny --workers 2 --epochs 2 --rounds 1 --json "$OUT/bench_loader.json"

if [[ "$FAIL" == 0 ]]; then
  echo "PASS: accelerator check ($([[ $DRY == 1 ]] && echo 'dry run on the CPU' || echo GPU)), $SECONDS s; $OUT"
else
  echo "FAIL: accelerator check, $SECONDS s; the failed steps above, details in $LOG"
  exit 1
fi
