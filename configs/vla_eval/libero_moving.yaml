# Moving-target LIBERO-Spatial under vla-eval (sync mode): the plate slides at P cm/s, the scenes, init states,
# seeds and success are sgac-eval's (eval_libero/vla_eval/benchmark.py). Serve a policy first (server_libero.yaml):
#   .venv/bin/python -m eval_libero.vla_eval.server --config configs/vla_eval/server_libero.yaml
#   .venv/bin/vla-eval run --no-docker -c configs/vla_eval/libero_moving.yaml
# Overrides as for any vla-eval config: --param P=2.0, --benchmark-field episodes_per_task=10, --server-url ...
server:
  url: "ws://127.0.0.1:8000"
  timeout: 120.0           # seconds per action; a guided call on one CPU core takes ~0.1 s

output_dir: "./results/vla_eval"
render: cpu                # the low-dim built-in policies render nothing; camera policies render with OSMesa

benchmarks:
  - benchmark: "eval_libero.vla_eval.benchmark:MovingTargetBenchmark"
    subname: libero_moving
    episodes_per_task: 10  # init states first_init ... first_init + 9 (the development range 0-9)
    # max_steps: null      # null: the benchmark's (220 control steps after 10 wait steps, as sgac-eval)
    params:
      benchmark: libero_spatial
      P: 1.0               # plate speed, cm/s (0: the static LIBERO-Spatial)
      seed: 7              # base seed (sgac-eval --seeds); episode seeds derive from it, the task and the init
      first_init: 0
      tasks: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
      num_wait_steps: 10
      start: first_step    # or: grasp (the plate starts once the bowl is lifted 2 cm)
      # convention / obs_mode / image_size / render: null here = what the model server's policy asks for
