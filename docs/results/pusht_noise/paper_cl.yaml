# Push-T, BID's "stochastic action" setting (noise 1.0 on the executed actions, rho 0.9), the paper's settings:
# DDIM-30; EMA lambda 0.5 (queries every step); BID closed loop (h = 1, decay 0.5: BID's eval_bid.sh for noise 1.0);
# SG w = 2.23 (the paper's Push-T w for its stochastic setting), closed loop; AC tau = 0.97 (the paper's CL threshold),
# a query every step, append, in the checkpoint's normalised action space.
policy:
  ddim_steps: 30
methods:
  ema: {lam: 0.5}
  bid: {h: 1, beta: 0.5}
  sg: {w: 2.23}
  ac: {tau: 0.97, blend: null, period: 1, stats: checkpoint}
  sg+ac: {w: 2.23, tau: 0.97, blend: null, period: 1, stats: checkpoint}
noise:
  correlation: 0.9
run:
  benchmark: pusht
  tasks: [0]
