# activation steering of the camera policy's VLM block 0 (w = 1, cached mode)
methods:
  sg: {kind: activation, layers: [0]}
