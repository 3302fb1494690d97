# The arm-only scaled comparison at its calibrated threshold (tau = 0.9), querying every 2nd control step; a keep
# blends the plan with the new chunk as EMA does (lambda = 0.5), a disagreement replaces it: 0.5x closed loop's calls.
methods:
  ac: {gripper: 6, stats: checkpoint, center: false, tau: 0.9, blend: 0.5, period: 2}
