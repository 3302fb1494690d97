# As ac_arm_scaled.yaml, over a window of the next 4 actions instead of the head alone.
methods:
  ac: {gripper: 6, stats: checkpoint, center: false, window: 4, tau: 0.97, blend: null, period: 1}
