#!/usr/bin/env bash
# The real-time table (docs/results/realtime, planned 2026-12-15): ol cl ema bid ac sg sg+ac at P = 1 cm/s on all 10
# tasks x init states 10-19, L in {0, 100, 300} ms, the built-in policy. Hours of CPU; resumable: rerun to continue.
#
#   scripts/reproduce_realtime.sh                          # the study: runs/studies/realtime/<k>, then the export
#   STUDY=/tmp/rt/realtime RUNS=/tmp/rt/runs TASKS="0" FIRST_INIT=0 EPISODES=1 MAX_STEPS=40 \
#       scripts/reproduce_realtime.sh                      # a tiny plan on the development set, outside docs/
#
# The commands are the study plan's own (STUDY/study.json "commands": the L = 0 check on task 0, then one sgac-eval
# run per latency L > 0; the default STUDY is docs/results/realtime). The L = 0 arms are the main table's P = 1
# records (`python -m eval_libero.reporting.report run main`); TASKS / FIRST_INIT / EPISODES / MAX_STEPS shrink them for a check, WORKERS sets
# --workers (default 2). After every run the records are exported (trimmed) into STUDY/results.jsonl with
# `python -m eval_libero.reporting.report export`, so the study file grows as the runs finish; `python -m eval_libero.reporting.report`
# then renders docs/RESULTS.md from it. Each run is seeded with STUDY/results.jsonl (`sgac-eval --resume-from`), so
# on a fresh clone, where runs/ is empty, the committed episodes are not run again; an export never drops one.
set -euo pipefail
cd "$(dirname "$0")/.."
STUDY=${STUDY:-docs/results/realtime}
RUNS=${RUNS:-runs/studies/realtime}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 HF_HUB_OFFLINE=1 TOKENIZERS_PARALLELISM=false
PY=${PYTHON:-.venv/bin/python}
[ -f "$STUDY/study.json" ] || { echo "no study plan at $STUDY/study.json" >&2; exit 2; }
mkdir -p "$RUNS"
CONFIG="$RUNS/config.yaml"
if [ -n "${MAX_STEPS:-}" ]; then printf 'env: {max_steps: %s}\n' "$MAX_STEPS" > "$CONFIG"; else : > "$CONFIG"; fi
# one line per run: its arguments, shell-quoted, with the shrinking overrides applied
mapfile -t RUN_ARGS < <("$PY" - "$STUDY/study.json" <<'PY'
import json, os, shlex, sys

plan = json.load(open(sys.argv[1], encoding="utf-8"))
overrides = {"--tasks": os.environ.get("TASKS"), "--first-init": os.environ.get("FIRST_INIT"),
             "--episodes": os.environ.get("EPISODES")}
for command in plan["commands"]:
    args, i = [], 0
    while i < len(command):
        arg = command[i]
        if arg in overrides and overrides[arg] is not None:
            args += [arg, *overrides[arg].split()]
            i += 1
            while i < len(command) and not command[i].startswith("--"):
                i += 1
            continue
        args.append(arg)
        i += 1
    print(shlex.join(args))
PY
)
k=0
for line in "${RUN_ARGS[@]}"; do
    eval "args=($line)"
    out="$RUNS/$k"
    echo "== run $k: sgac-eval ${args[*]} --out $out" >&2
    seed=()  # a fresh clone resumes from the committed records (same setup only) instead of rerunning them
    [ -f "$STUDY/results.jsonl" ] && seed=(--resume-from "$STUDY/results.jsonl")
    "$PY" -m eval_libero.cli "${args[@]}" --config "$CONFIG" --workers "${WORKERS:-2}" --no-progress --out "$out" \
        "${seed[@]}"
    outs=()
    for j in $(seq 0 "$k"); do [ -f "$RUNS/$j/results.jsonl" ] && outs+=("$RUNS/$j"); done
    "$PY" -m eval_libero.reporting.report --results "$(dirname "$STUDY")" export "$(basename "$STUDY")" --from "${outs[@]}"
    k=$((k + 1))
done
