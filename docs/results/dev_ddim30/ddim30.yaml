# The built-in policy sampled with DDIM-30 (the paper's sampler) instead of its own DDIM-10.
policy:
  ddim_steps: 30
