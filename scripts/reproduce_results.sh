#!/usr/bin/env bash
# Re-run every evaluation of the superseded session-2 page docs/history/RESULTS_v3_session2.md (resumable: rerun to continue).
# The current page, docs/RESULTS.md, is produced by `python -m eval_libero.reporting.report run <study>` for each study in docs/results/.
#   [FROM_STEP=N] scripts/reproduce_results.sh [POLICY_DIR] [WEAK_DIR]     (FROM_STEP skips steps 1..N-1)
# POLICY_DIR defaults to the shipped policy; WEAK_DIR (BID's and AutoGuidance's weak checkpoint) to the early
# snapshot that `python -m eval_libero.training.train_default_policy ... --snapshot-every 5000` keeps (docs/default_policy.md).
set -euo pipefail
cd "$(dirname "$0")/.."
POLICY=${1:-eval_libero/assets/default_policy}
WEAK=${2:-runs/default_policy/snapshots/step_005000}
# the main job (`make demo`, runs/sgac-eval-quick) ran first; its episodes with init states 0-1 are copied into
# step 2's folder when present (same episode identities and seeds), so they are not run twice
OUT=${OUT:-runs/results}
export OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1
EVAL=(.venv/bin/sgac-eval --policy "$POLICY" --workers "${WORKERS:-2}" --no-progress)
WEAK_CFG="$OUT/weak.yaml"
mkdir -p "$OUT"
FROM=${FROM_STEP:-1}
step() { [ "$FROM" -le "$1" ]; }
printf 'methods:\n  bid: {weak_checkpoint: %s}\n  ag: {weak_checkpoint: %s}\n' "$WEAK" "$WEAK" > "$WEAK_CFG"

# 1. vanilla open loop at P = 0, every task (the acceptance number)
step 1 && "${EVAL[@]}" --methods ol --P 0 --tasks all --episodes 10 --out "$OUT/ol_p0"
# 2. every method at P = 0 and 2 cm/s, every task
step 2 && mkdir -p "$OUT/methods_p0_p2"
if step 2 && [ -f runs/sgac-eval-quick/results.jsonl ] && [ ! -f "$OUT/methods_p0_p2/results.jsonl" ]; then
    .venv/bin/python - "$OUT/methods_p0_p2/results.jsonl" <<'PY'
import json, sys
with open("runs/sgac-eval-quick/results.jsonl") as src, open(sys.argv[1], "w") as dst:
    for line in src:
        record = json.loads(line)
        if record["init"] < 2 and record["method"] != "bid":  # bid here has a weak checkpoint, so it differs
            dst.write(line)
PY
fi
step 2 && "${EVAL[@]}" --config "$WEAK_CFG" --methods ol cl ema bid ac sg sg+ac ag --P 0 2 --tasks all --episodes 2 \
    --out "$OUT/methods_p0_p2"
# 3. the paper's headline rows at P = 1 and 3 cm/s
step 3 && "${EVAL[@]}" --methods ol cl sg+ac --P 1 3 --tasks 0 2 4 6 8 --episodes 1 --out "$OUT/methods_p1_p3"
# 4. w sweep of SG (closed loop) at two P levels
step 4 && "${EVAL[@]}" --methods sg --sweep sg.w=0,0.5,1,1.5,2,3 --P 0 2 --tasks 0 8 --episodes 1 --out "$OUT/w_sweep"
# 5. AC's tau next to EMA's lambda
step 5 && "${EVAL[@]}" --methods ac ema --sweep ac.tau=0.9,0.95,0.97,0.99 --sweep ema.lam=0.1,0.3,0.5,0.7,0.9 --P 0 2 \
    --tasks 0 8 --episodes 1 --out "$OUT/tau_lambda_sweep"
# 6. AC on the 8-action chunk LeRobot executes (policy.full_chunk: false) instead of the 15-action full future
printf 'policy: {full_chunk: false}\n' > "$OUT/chunk8.yaml"
step 6 && "${EVAL[@]}" --config "$OUT/chunk8.yaml" --methods ac --P 0 2 --tasks all --episodes 1 --out "$OUT/ac_chunk8"
true
