# ac_arm_scaled.yaml with the probe of ac_probe2.yaml.
methods:
  ac: {gripper: 6, stats: checkpoint, center: false, probe: 2, tau: 0.97, blend: null, period: 1}
