#!/usr/bin/env bash
# Run the Push-T Table 1 study (docs/results/pusht_table1/study.json) in its planned order, exporting the records
# into the study after every command. Resumable: a rerun skips every recorded episode. WORKERS sets the worker count
# (results do not depend on it).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-runs/pusht_table1}
WORKERS=${WORKERS:-1}
export OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1
"$PY" - <<'PY' > "$OUT.commands"
import json
for args in json.load(open("docs/results/pusht_table1/study.json"))["commands"]:
    print(" ".join(args))
PY
while read -r line; do
    # shellcheck disable=SC2086
    "$PY" -m eval_libero.cli $line --workers "$WORKERS" --out "$OUT" --no-progress
    "$PY" -m eval_libero.reporting.report export pusht_table1 --from "$OUT"
done < "$OUT.commands"
