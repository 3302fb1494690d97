# Freshness: a keep retains only the plan's next 4 actions (an executed action is at most 4 steps old).
methods:
  ac: {keep: 4, tau: 0.97, blend: null, period: 1}
