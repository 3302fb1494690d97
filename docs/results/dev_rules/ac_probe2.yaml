# The cheap probe: stop the DDIM sampler after 2 of its 10 steps when the clean-sample prediction there agrees with
# the plan (a keep costs 2 denoiser evaluations instead of 10); a disagreement finishes the same sample.
methods:
  ac: {probe: 2, tau: 0.97, blend: null, period: 1}
