"""Moving-target LIBERO-Spatial evaluation harness and the ``sgac-eval`` command (see docs/eval_libero.md).

Submodules are imported where used (LIBERO, MuJoCo and LeRobot are heavy): ``env`` (the environment),
``moving_target`` (the perturbation), ``expert`` (the scripted expert), ``recorder`` (demonstrations),
``policies`` / ``methods`` / ``config`` / ``runner`` / ``summary`` (the evaluation) and ``cli``.
"""
