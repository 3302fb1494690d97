# The arm-only scaled comparison at its calibrated threshold (tau = 0.9, the 5 % quantile of two samples' similarity
# at one observation), querying every 2nd control step: 0.5x closed loop's model calls.
methods:
  ac: {gripper: 6, stats: checkpoint, center: false, tau: 0.9, period: 2, blend: null}
