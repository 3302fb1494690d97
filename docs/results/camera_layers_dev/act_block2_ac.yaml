# Activation steering of the camera policy's block 2 (chosen on camera_layers_dev), w = 1, cached mode,
# under the library's shipped adaptive executor (a query every 2nd step, every chunk kept and blended with 0.5),
# pinned here so the arm does not move if that default ever changes. In cached mode the past is the previous
# query's block activations, so at period 2 the steering compares with the state 2 control steps back.
methods:
  sg+ac: {kind: activation, layers: [2], tau: -1.0, blend: 0.5, period: 2}
