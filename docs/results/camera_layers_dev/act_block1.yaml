# activation steering of the camera policy's VLM block 1 (w = 1, cached mode)
methods:
  sg: {kind: activation, layers: [1]}
