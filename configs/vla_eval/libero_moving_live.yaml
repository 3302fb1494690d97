# Moving-target LIBERO-Spatial in vla-eval's live mode: the simulator steps on the wall clock at 20 Hz (LIBERO's
# control rate) whether or not an action has arrived; a tick without a fresh action runs the benchmark's hold
# (params.idle: still = zero motion with the gripper kept; LIBERO's no-op before the first action).
#   .venv/bin/python -m eval_libero.vla_eval.server --config configs/vla_eval/server_libero.yaml
#   .venv/bin/vla-eval run --no-docker -c configs/vla_eval/libero_moving_live.yaml
server:
  url: "ws://127.0.0.1:8000"
  timeout: 120.0

output_dir: "./results/vla_eval"
render: cpu

benchmarks:
  - benchmark: "eval_libero.vla_eval.benchmark:MovingTargetBenchmark"
    subname: libero_moving_live
    mode: live
    hz: 20.0               # LIBERO's control rate (50 ms per step, as sgac-eval --realtime)
    pace: 1.0              # real time; paced: false runs the clock as fast as the simulator steps
    episodes_per_task: 10
    params:
      benchmark: libero_spatial
      P: 1.0
      seed: 7
      first_init: 0
      tasks: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
      idle: still          # or: repeat (the last action again)
