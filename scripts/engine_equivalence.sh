#!/usr/bin/env bash
# The fixed plan of the one-engine rewrite's (6c7a1f5) "records do not change" check, into OUT/{n1,n8,rt1,rt8}: every
# method at P = 1 on tasks 0 and 3 (init states 0-1, seed 0) with 1 and 8 environments per worker, and --realtime
# --latency-ms 100 for ol, ol+prefetch, ema and ac. Run it on two commits, then compare each folder pair with
#   .venv/bin/python scripts/compare_records.py BEFORE/n1/results.jsonl AFTER/n1/results.jsonl
# About 15 CPU-minutes per folder on this machine (the two N run in parallel: one core each).
set -euo pipefail
OUT=${1:?usage: scripts/engine_equivalence.sh OUT}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 HF_HUB_OFFLINE=1 MUJOCO_GL=${MUJOCO_GL:-egl}
PY=${PY:-.venv/bin/python}
COMMON=(--policy default --P 1 --tasks 0 3 --first-init 0 --episodes 2 --seeds 0 --workers 1 --no-progress)
RT=(--methods ol ema ac --sweep ol.prefetch=false,true --realtime --latency-ms 100)
for n in 1 8; do
  (
    "$PY" -m eval_libero.cli "${COMMON[@]}" --methods ol cl ema bid ac sg sg+ac ag --envs-per-worker "$n" \
      --out "$OUT/n$n" > "$OUT.n$n.log" 2>&1
    "$PY" -m eval_libero.cli "${COMMON[@]}" "${RT[@]}" --envs-per-worker "$n" --out "$OUT/rt$n" > "$OUT.rt$n.log" 2>&1
  ) &
done
wait
