"""The simulation: LIBERO-Spatial as the harness runs it.

``tasks`` (the suite's constants), ``env`` (:class:`~eval_libero.sim.env.LiberoSpatialEnv`: init states, wait
steps, success), ``conventions`` (the observation layouts: low-dim, LeRobot's, OpenVLA-OFT's), ``moving_target``
(the sliding plate), ``expert`` (the scripted expert), ``video`` and ``libero_config`` (LIBERO's own config file).
"""
