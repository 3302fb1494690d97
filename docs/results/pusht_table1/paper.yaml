# Push-T, the paper's Table 1 protocol: its settings (sgac_paper.tex, appendix table), fixed before any reporting
# episode. DDIM-30; EMA lambda 0.5; SG w = 2.23 (the paper's Push-T w, stochastic setting), delta_t 1, closed loop;
# AC: a query every step, keep while cos(queue[0], new[0]) >= 0.97 (the paper's CL threshold), appending the new
# chunk's last action, else replace; compared in the checkpoint's normalised action space (stats: checkpoint), where
# Diffusion Policy's model produces its actions (uncentred cosines of absolute pixel positions are ~1 for any pair).
policy:
  ddim_steps: 30
methods:
  ema: {lam: 0.5}
  sg: {w: 2.23}
  ac: {tau: 0.97, blend: null, period: 1, stats: checkpoint}
  sg+ac: {w: 2.23, tau: 0.97, blend: null, period: 1, stats: checkpoint}
run:
  benchmark: pusht
  tasks: [0]
