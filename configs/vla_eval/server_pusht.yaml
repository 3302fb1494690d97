# The model server for configs/vla_eval/pusht_moving.yaml: the built-in Push-T policy under sg+ac with the
# paper's DDIM-30 (configs/pusht.yaml).
#   .venv/bin/python -m eval_libero.vla_eval.server --config configs/vla_eval/server_pusht.yaml
script: "eval_libero/vla_eval/server.py"
args:
  port: 8000               # the server's address (vla-eval's convention: under args)
  host: 127.0.0.1
  policy: pusht
  method: sg+ac
  w: 1.0
  ddim_steps: 30
