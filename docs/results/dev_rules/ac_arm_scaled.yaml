# AC compares the arm only, each dimension divided by the checkpoint's half-range (no centring); gripper separate.
methods:
  ac: {gripper: 6, stats: checkpoint, center: false, tau: 0.97, blend: null, period: 1}
