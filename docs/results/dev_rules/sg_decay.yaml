# Self-guidance with w decaying linearly over the DDIM steps (w at the first, w / K at the last).
methods:
  sg: {w: 1.0, w_schedule: decay}
