# The paper's comparison, querying every 2nd control step; a keep blends the plan with the new chunk as EMA does
# (lambda = 0.5), a disagreement replaces the plan: 0.5x closed loop's model calls.
methods:
  ac: {blend: 0.5, period: 2, tau: 0.97}
