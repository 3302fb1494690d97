# Push-T: self-guidance and the paper's SG + AC at the settings chosen on the development states (docs/results/pusht_dev:
# the w and the tau with the highest mean max coverage there, at P = 1), every other setting as pusht_table1's paper.yaml
# (DDIM-30, delta_t 1, closed loop; AC a query every step, append, normalised first actions).
policy:
  ddim_steps: 30
methods:
  sg: {w: 0.5}
  sg+ac: {w: 0.5, tau: 0.997, blend: null, period: 1, stats: checkpoint}
run:
  benchmark: pusht
  tasks: [0]
