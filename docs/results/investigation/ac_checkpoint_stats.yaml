# Base of the investigation's "ac τ=… norm" arms (with --sweep ac.tau=0.97,0.99): AC compares the actions in the
# checkpoint's normalised action space (its postprocessor's statistics) instead of env units.
methods:
  ac: {stats: checkpoint, tau: 0.97, blend: null, period: 1}
