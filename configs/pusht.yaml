# sgac-eval --config configs/pusht.yaml: Push-T (Diffusion Policy's low-dim task) with BID's moving block.
# Every key not given here is the built-in default (configs/libero_spatial.yaml spells them out).
policy:
  ddim_steps: 30       # the paper's DDIM-30 (the shipped checkpoint's config says 10)

env:
  max_steps: null      # null: 300 control steps, 400 under move (BID's eval_bid.py)

moving_target:
  levels: [0.0, 1.0, 2.0, 3.0]   # P: block displacement in px per control step on x and y (BID's perturb_level)

noise:
  levels: [0.0]
  correlation: 0.9

run:
  benchmark: pusht
  methods: [ol, cl, ema, bid, ac, sg, sg+ac]
  tasks: [0]           # Push-T has one task
  episodes: 100        # init states = reset seeds first_init ... first_init + episodes - 1
  first_init: 0        # development: 0-99; reporting: 100-399; the demonstrations' 100000+ are never evaluated
  seeds: [7]
  workers: 1
  out: runs/pusht
