# Moving-target Push-T under vla-eval: the block is moved by (+P, +P) px after every control step (BID's
# perturb_level), init state i = reset seed i (development 0-99), success = coverage >= 0.95; the result JSON
# also carries mean_max_coverage and mean_final_coverage.
#   .venv/bin/python -m eval_libero.vla_eval.server --config configs/vla_eval/server_pusht.yaml
#   .venv/bin/vla-eval run --no-docker -c configs/vla_eval/pusht_moving.yaml
server:
  url: "ws://127.0.0.1:8000"
  timeout: 120.0

output_dir: "./results/vla_eval"
render: cpu

benchmarks:
  - benchmark: "eval_libero.vla_eval.benchmark:MovingTargetBenchmark"
    subname: pusht_moving
    episodes_per_task: 10  # reset seeds first_init ... first_init + 9
    # max_steps: null      # null: the benchmark's (400 control steps under move, 300 without)
    params:
      benchmark: pusht
      P: 1.0               # px per control step (0: the static task)
      seed: 7
      first_init: 0
      idle: repeat         # live mode's hold: the last target (the agent's position before the first)
