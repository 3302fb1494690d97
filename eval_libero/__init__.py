"""Moving-target LIBERO-Spatial evaluation harness and the ``sgac-eval`` command (see docs/eval_libero.md).

Submodules are imported where used (LIBERO, MuJoCo and LeRobot are heavy): ``sim`` (the environment, observation
conventions, the moving plate, the scripted expert), ``policies`` (``--policy`` sources), ``run`` (arms, planning,
the one episode loop, pool / Ray backends, records), ``reporting`` (summaries, paired statistics, the results
page), ``training`` (demonstrations and the built-in policy's training), ``config`` and ``cli``.
"""
