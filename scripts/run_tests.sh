#!/usr/bin/env bash
# Run the test suite with one torch thread. pytest's exit code 5 ("no tests collected") is a failure when
# test files exist, since then tests were expected.
set -u
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 HF_HUB_OFFLINE=1 TOKENIZERS_PARALLELISM=false MUJOCO_GL=${MUJOCO_GL:-egl}
# The parallel part: two workers by default (this machine's cores; PYTEST_WORKERS=0 runs it in one process), each
# test file on one worker (tests/conftest.py). Then the tests marked serial (a local Ray cluster, real-time
# loopbacks) run alone. Exit 5 ("no tests collected") of one part is fine when the other ran tests.
workers=${PYTEST_WORKERS:-2}
if [ "$workers" -gt 0 ] 2>/dev/null; then
  .venv/bin/python -m pytest -n "$workers" --dist loadgroup -m "not serial" "$@"
else
  .venv/bin/python -m pytest -m "not serial" "$@"
fi
first=$?
.venv/bin/python -m pytest -m serial "$@"
second=$?
if [ "$first" -eq 5 ] && [ "$second" -eq 5 ]; then
  rc=5
elif [ "$first" -ne 0 ] && [ "$first" -ne 5 ]; then
  rc=$first
elif [ "$second" -ne 0 ] && [ "$second" -ne 5 ]; then
  rc=$second
else
  rc=0
fi
if [ "$rc" -eq 5 ]; then
  if ls tests/test_*.py >/dev/null 2>&1; then
    echo "pytest collected no tests although tests/ has test files" >&2
    exit 5
  fi
  exit 0
fi
exit "$rc"
