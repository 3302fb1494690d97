# The paper's AC that queries every 2nd control step (and whenever its plan runs out): 0.5x closed loop's model
# calls, the compute target of docs/adaptive_rules.md.
methods:
  ac: {period: 2, tau: 0.97, blend: null}
