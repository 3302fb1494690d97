# Base of the investigation's "ac τ=… 8-chunk" arms (with --sweep ac.tau=0.97,0.99): AC sees only the first 8
# actions of every predicted chunk (the built-in policy's n_action_steps) instead of the whole predicted future.
methods:
  ac: {chunk: 8, tau: 0.97, blend: null, period: 1}
