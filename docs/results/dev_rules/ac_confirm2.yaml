# Confirm before switching: two samples per step; keep when either agrees, else take the one nearest the plan.
methods:
  ac: {confirm: 2, tau: 0.97, blend: null, period: 1}
