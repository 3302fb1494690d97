# Self-guidance with w applied over the first half of the DDIM steps only (sgac_vla.guidance.WEIGHT_SCHEDULES).
methods:
  sg: {w: 1.0, w_schedule: early}
