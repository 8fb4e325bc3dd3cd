#!/usr/bin/env bash
# One-GPU check of both twins, under 8 minutes on a CUDA machine:
#   1. pmjax and pmtorch train steps on the GPU (tiny preset, 8 synthetic scenes), float32 and
#      with the frozen block in bfloat16 (llm.compute_dtype=bfloat16)
#   2. parity check with both twins on the GPU (pmtorch --torch-device cuda; JAX float32
#      matmuls at full precision), then pmtorch on the GPU against JAX on the CPU: both must pass
#   3. the bench JSON of both twins in bfloat16 on the GPU (pmtorch bench --device cuda: its
#      train step, latency and frozen-block timings) and the loader bench
# Everything lands in $OUT (default runs/accelerator_check); the last line says PASS or FAIL.
#
#   scripts/accelerator_check.sh            on the GPU machine
#   scripts/accelerator_check.sh --cpu      dry run on a CPU machine (DRY_RUN=1 is the same):
#                                           every step, JAX on the CPU, pmtorch --device cpu
#
# No `pip install` is needed: the commands run from this checkout (PYTHONPATH), with whatever
# jax, jaxlib + CUDA plugin and torch the machine has (nothing here pins a version; the first
# step prints them). Besides those it needs flax, optax, orbax-checkpoint, safetensors, numpy,
# pandas, pyarrow, matplotlib, tqdm, grain and av2; the first step names any that is missing.
# On a machine without a registry carry wheels, e.g. `pip download --no-deps -d whl
# grain==0.2.19 array-record portpicker av2==0.3.6 universal-pathlib pathlib-abc` and
# `pip install --no-deps --target /tmp/site whl/*.whl; export PYTHONPATH=/tmp/site`.
set -uo pipefail

cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
PY=${PYTHON:-python}
DRY=${DRY_RUN:-0}
[[ "${1:-}" == "--cpu" ]] && DRY=1
OUT=${OUT:-runs/accelerator_check}
mkdir -p "$OUT"
LOG="$OUT/check.log"
: > "$LOG"
FAIL=0
# the processes run one after the other: each takes GPU memory as it needs it
export XLA_PYTHON_CLIENT_PREALLOCATE=false
# JAX's persistent compilation cache (every JAX process of the check): a re-run loads the
# compiled programs instead of compiling them again (minutes on a small CPU)
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$OUT/xla_cache}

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

# cli PACKAGE ARGS...: PACKAGE.cli.main(ARGS) of this checkout (no console script needed)
cli=("$PY" -c 'import importlib, sys; sys.exit(importlib.import_module(sys.argv[1] + ".cli").main(sys.argv[2:]))')

step() {  # step NAME SECONDS CMD...: runs CMD with a time limit, logs, records failure
  local name=$1 limit=$(($2 * SCALE))
  shift 2
  local t0=$SECONDS
  echo "== $name: $*" | tee -a "$LOG"
  if timeout "$limit" "$@" >>"$LOG" 2>&1; then
    echo "   ok ($((SECONDS - t0)) s)" | tee -a "$LOG"
  else
    echo "   FAILED (exit $?, $((SECONDS - t0)) s, limit $limit s; see $LOG)" | tee -a "$LOG"
    FAIL=1
  fi
}

"$PY" - "$DRY" 2>&1 <<'EOF' | tee -a "$LOG"
import importlib, sys
need = ["jax", "jaxlib", "torch", "flax", "optax", "orbax.checkpoint", "safetensors", "numpy",
        "pandas", "pyarrow", "matplotlib", "tqdm", "grain", "av2"]
missing, got = [], []
for name in need:
    try:
        m = importlib.import_module(name)
        got.append(f"{name} {getattr(m, '__version__', '?')}")
    except Exception as e:  # noqa: BLE001 - any import failure is reported the same way
        missing.append(f"{name} ({type(e).__name__}: {e})")
print("python", sys.version.split()[0], "|", ", ".join(got))
if missing:
    print("FAIL: missing Python packages:", "; ".join(missing), "(see the script's header)")
    sys.exit(1)
import jax, torch
print("jax devices", jax.devices(), "| torch cuda", torch.cuda.is_available(),
      torch.cuda.get_device_name(0) if torch.cuda.is_available() else "")
if sys.argv[1] != "1":
    if jax.default_backend() != "gpu":
        sys.exit("FAIL: JAX sees no GPU (jaxlib without its CUDA plugin?); --cpu for a dry run")
    if not torch.cuda.is_available():
        sys.exit("FAIL: torch sees no CUDA device; --cpu for a dry run")
EOF
[[ "${PIPESTATUS[0]}" == 0 ]] || { echo "FAIL: accelerator check: the environment above" | tee -a "$LOG"; exit 1; }

TRAIN_SET=(--set "train.max_steps=$STEPS" --set train.epochs=1 --set train.eval_every_epochs=1
           --set eval.plot_scenes=0)
for dtype in float32 bfloat16; do
  step "pmjax train ($dtype)" 240 "${cli[@]}" pmjax train --config tiny --synthetic 8 --quiet \
    --out "$OUT/jax_$dtype" --overwrite "${TRAIN_SET[@]}" --set "llm.compute_dtype=$dtype"
  step "pmtorch train ($dtype)" 180 "${cli[@]}" pmtorch train --config tiny --synthetic 8 --quiet \
    --device "$TDEV" --out "$OUT/torch_$dtype" --overwrite "${TRAIN_SET[@]}" \
    --set "llm.compute_dtype=$dtype"
done

# JAX's float32 matmuls on a GPU default to TF32 inputs: the parity tolerances are float32's
step "parity check (both twins on $TDEV)" 150 \
  env JAX_DEFAULT_MATMUL_PRECISION=highest \
  "${cli[@]}" parity check --config tiny --precision float32 --torch-device "$TDEV" \
  --json "$OUT/parity_accel.json"
step "parity check (pmtorch on $TDEV, JAX on cpu)" 150 env JAX_PLATFORMS=cpu \
  "${cli[@]}" parity check --config tiny --precision float32 --torch-device "$TDEV" \
  --json "$OUT/parity_cpu.json"
step "parity: both reports pass" 30 "$PY" - "$OUT/parity_accel.json" \
  "$OUT/parity_cpu.json" <<'EOF'
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:3])
print("accelerator ok:", a.get("ok"), " cpu ok:", b.get("ok"))
sys.exit(0 if a.get("ok") and b.get("ok") else 1)
EOF

BENCH_SET=(--config tiny --steps 5 --synthetic 8 --set llm.compute_dtype=bfloat16)
step "pmjax bench (bfloat16)" 150 "${cli[@]}" pmjax bench "${BENCH_SET[@]}" --json "$OUT/bench_jax.json"
step "pmtorch bench (bfloat16)" 120 "${cli[@]}" pmtorch bench "${BENCH_SET[@]}" \
  --device "$TDEV" --json "$OUT/bench_torch.json"
step "loader bench" 120 "${cli[@]}" pmcore bench loader --data "$OUT/jax_float32/data/processed" \
  --config tiny --workers 2 --epochs 2 --rounds 1 --json "$OUT/bench_loader.json"

if [[ "$FAIL" == 0 ]]; then
  echo "PASS: accelerator check ($([[ $DRY == 1 ]] && echo 'dry run on the CPU' || echo GPU)), $SECONDS s; $OUT" | tee -a "$LOG"
else
  echo "FAIL: accelerator check, $SECONDS s; the failed steps above, details in $LOG" | tee -a "$LOG"
  exit 1
fi
