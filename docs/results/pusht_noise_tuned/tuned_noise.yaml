# Push-T, BID's "stochastic action" setting (noise 1.0 on the executed actions, rho 0.9, as docs/results/pusht_noise),
# with self-guidance and the paper's SG + AC at the settings chosen on the development states (docs/results/pusht_dev,
# P = 1, no noise: the settings of docs/results/pusht_tuned/tuned.yaml), every other setting as pusht_noise's
# paper_cl.yaml (DDIM-30, delta_t 1, closed loop; AC a query every step, append, normalised first actions).
policy:
  ddim_steps: 30
methods:
  sg: {w: 0.5}
  sg+ac: {w: 0.5, tau: 0.997, blend: null, period: 1, stats: checkpoint}
noise:
  correlation: 0.9
run:
  benchmark: pusht
  tasks: [0]
