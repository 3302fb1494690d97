# EMA at half rate: query every 2nd control step and always keep (tau = -1: every cosine is >= -1), blending the
# plan with the new chunk (lambda = 0.5) as EMA does; no replans. 0.5x closed loop's model calls.
methods:
  ac: {tau: -1.0, blend: 0.5, period: 2}
