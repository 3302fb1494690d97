#!/usr/bin/env bash
# Run the test suite with one torch thread. pytest's exit code 5 ("no tests collected") is a failure when
# test files exist, since then tests were expected.
set -u
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 HF_HUB_OFFLINE=1 TOKENIZERS_PARALLELISM=false MUJOCO_GL=${MUJOCO_GL:-egl}
.venv/bin/python -m pytest "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  if ls tests/test_*.py >/dev/null 2>&1; then
    echo "pytest collected no tests although tests/ has test files" >&2
    exit 5
  fi
  exit 0
fi
exit "$rc"
