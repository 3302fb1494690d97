# The model server for configs/vla_eval/libero_*.yaml: a policy under one of sgac-eval's methods, executed on the
# server (eval_libero/vla_eval/server.py). jsonargparse maps args.* onto SGACModelServer's arguments:
#   .venv/bin/python -m eval_libero.vla_eval.server --config configs/vla_eval/server_libero.yaml [--args.w 2.0]
script: "eval_libero/vla_eval/server.py"
args:
  port: 8000               # the server's address (vla-eval's convention: under args)
  host: 127.0.0.1
  policy: default          # default | moving | camera | a LeRobot checkpoint directory
  method: sg+ac            # ol | cl | ema | bid | ac | sg | sg+ac | ag | rtc (the harness's methods)
  w: 1.0                   # self-guidance weight (sg, sg+ac, ag)
  kind: auto               # auto | activation | velocity | epsilon (sg, sg+ac)
  layers: null             # transformer blocks for kind: activation, e.g. [-2, -1]
  params:                  # the method's other parameters (configs/libero_spatial.yaml, methods:)
    tau: -1.0
    blend: 0.5
    period: 2
  ddim_steps: null         # null: the checkpoint's own denoising steps
  device: null             # null: CUDA when available, else CPU
