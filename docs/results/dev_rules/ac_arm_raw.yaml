# AC compares the arm only (dimensions 0-5, env units); the gripper command always comes from the newest chunk.
methods:
  ac: {gripper: 6, tau: 0.97, blend: null, period: 1}
