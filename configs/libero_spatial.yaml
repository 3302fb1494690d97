# sgac-eval on moving-target LIBERO-Spatial: the paper's hyper-parameters and the harness defaults.
# Every key is optional (the built-in defaults are these values); an unknown key is an error.
# Use: sgac-eval --config configs/libero_spatial.yaml [--policy ...] [flags override the run: section]

policy:
  horizon: 16          # H, action chunk length (the scripted expert repeats its action over the chunk)
  ddim_steps: null     # denoising steps of a LeRobot diffusion checkpoint; null = the checkpoint's own
                       # (the paper samples with DDIM-30; the policies are trained with n_obs_steps = 2)
  full_chunk: true     # a diffusion checkpoint returns its whole predicted future (15 of H = 16), not n_action_steps
  device: null         # torch device for checkpoint policies; null = CUDA when available, else CPU
  options: {}          # keyword arguments for a py:module:factory plugin policy
  convention: null     # observation layout: lowdim | lerobot | oft; null = detected from the checkpoint's features
                       # (LeRobot LIBERO keys observation.images.image/.image2 or an 8-d state -> lerobot)
  rename_map: {}       # environment key -> policy key, as lerobot-eval --rename_map

methods:               # parameters of each method (see eval_libero/methods/)
  ol: {h: null}                                    # open loop: execute h actions per chunk (null: the checkpoint's
                                                   # n_action_steps, 8 = H/2 for the built-in policy; else 8)
  cl: {}                                           # closed loop: replan every step
  ema: {lam: 0.5}                                  # temporal ensembling, weight of the old plan
  bid: {h: 8, num_samples: 15, num_modes: 3, beta: 0.99, weak_checkpoint: null}   # null: strong samples only
  ac: {tau: -1.0, metric: cos, stats: raw, chunk: null, blend: 0.5, period: 2}
  # the shipped rule (docs/adaptive_rules.md): a query every 2nd step, every chunk kept (tau -1) and blended
  # (0.5); the paper's AC is tau 0.97, blend null, period 1 (configs/paper_ac.yaml)
  # stats: raw (env units) | checkpoint (the checkpoint's normalised actions); chunk: null (the whole predicted
  # future) | N (AC sees the first N actions of each chunk, e.g. 8 = n_action_steps)
  sg: {w: 1.0, delta_t: 1, negative: past, kind: auto, layers: null, executor: cl}
  sg+ac: {w: 1.0, delta_t: 1, negative: past, kind: auto, layers: null, tau: -1.0, metric: cos, stats: raw, chunk: null,
          blend: 0.5, period: 2}
  # kind: auto (velocity guidance for pi0/pi05/SmolVLA, epsilon for DiffusionPolicy) | activation (steer the
  # transformer blocks in layers, e.g. [-2, -1], OpenVLA-OFT style) | velocity | epsilon
  ag: {w: 1.0, weak_checkpoint: null, executor: cl}   # AutoGuidance needs a weaker checkpoint directory
  rtc: {h: null, execution_horizon: 10, max_guidance_weight: 10.0, schedule: linear}   # real-time chunking (pi0 family)

env:                   # null = the observation convention's parity default (lowdim / lerobot / oft)
  max_steps: null      # control steps per episode (20 Hz), after the wait steps: 220 / 280 (LeRobot) / 220 (OFT)
  num_wait_steps: 10   # no-op steps after loading an init state (objects settle)
  image_size: null     # camera height = width, pixels: 128 / 360 (LeRobot) / 256 (OFT); a checkpoint's sgac_env.json first
  render: null         # camera render passes: parity (LIBERO's scene) | fast (no reflections, shadows, MSAA:
                       # 1.7x the camera steps/s on this CPU) | lowpoly (fast + simplified meshes: 3.95x) |
                       # {reflections: .., shadows: .., msaa: .., mesh_cells: ..}; null: the checkpoint's
                       # sgac_env.json (the built-in camera policy: lowpoly), else parity
  realtime:            # --realtime: the world keeps moving while the policy computes (docs/eval_libero.md)
    enabled: false
    latency_ms: 0.0    # L of every call (fixed model); k = ceil(L / 50 ms) control steps pass per call
    model: fixed       # or: measured (L = each call's wall time on this machine)
    method_latency_ms: {}   # per method a fixed L replacing latency_ms, e.g. {bid: 300}
    idle: still        # empty queue: still (zero motion, gripper kept) or repeat (the last action)

moving_target:
  levels: [0.0, 1.0, 2.0, 3.0, 5.0]   # P: plate speed in cm/s (0.5 mm per control step per cm/s)
  start: first_step                   # or: grasp (start once the bowl is lifted 2 cm)
  bounds: {x_min: -0.20, x_max: 0.10, y_min: 0.00, y_max: 0.32}   # reachable table area (world, m)

noise:                 # BID's temporally correlated action noise on the executed actions (--noise)
  levels: [0.0]        # strengths sigma; 0 = none
  correlation: 0.9     # rho: how much of the previous chunk's noise each new chunk keeps

run:                   # defaults of the command-line flags when this config is given
  benchmark: libero_spatial   # or: pusht (configs/pusht.yaml)
  methods: [cl, ol, ema, bid, ac, sg, sg+ac]   # guided methods are skipped for a policy without a model
  tasks: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  episodes: 50         # init states per task
  seeds: [7]
  workers: 1
  out: runs/sgac-eval
  max_attempts: 3      # attempts in all of an episode that ends in an error (a resume retries it until then)
  first_init: 0        # first init state: init states first_init ... first_init + episodes - 1
  envs_per_worker: 1   # environments per worker in lockstep, one batched policy call per step
