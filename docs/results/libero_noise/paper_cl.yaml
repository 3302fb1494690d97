# LIBERO-Spatial, BID's "stochastic action" setting on the executed 7-d actions (noise 1.0, rho 0.9), static plate,
# the built-in low-dim policy at its own DDIM-10: the paper's settings where it states them (EMA lambda 0.5; BID
# closed loop h = 1, decay 0.5 as BID's eval_bid.sh; AC tau = 0.97 querying every step, append) and the harness's SG
# (w = 1.0, the library default; the paper gives no LIBERO w).
methods:
  ema: {lam: 0.5}
  bid: {h: 1, beta: 0.5}
  ac: {tau: 0.97, blend: null, period: 1}
  sg+ac: {tau: 0.97, blend: null, period: 1}
noise:
  correlation: 0.9
