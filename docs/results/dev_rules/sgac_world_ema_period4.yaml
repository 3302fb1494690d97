# World-only self-guidance (the negative shifts only the object poses one step back) with the half-rate EMA rule
# at a quarter of the queries: query every 4th control step, always keep (tau = -1) and blend (lambda = 0.5). A
# guided query is one batched pass over [s_t, s_{t-1}], so this is 0.5x closed loop's model compute.
methods:
  sg+ac: {keys: [observation.environment_state], tau: -1.0, blend: 0.5, period: 4}
