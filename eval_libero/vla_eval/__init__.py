"""The harness for vla-eval users (``pip install 'sgac-vla[vla-eval]'``: ``vla-eval==0.8.0``).

* :mod:`eval_libero.vla_eval.benchmark` — :class:`~eval_libero.vla_eval.benchmark.MovingTargetBenchmark`, a
  vla-eval ``StepBenchmark`` over the harness's benchmarks: moving LIBERO-Spatial (the plate at P cm/s) and moving
  Push-T, the same scenes, init states, seeds and success as ``sgac-eval``; referenced from a vla-eval config as
  ``eval_libero.vla_eval.benchmark:MovingTargetBenchmark``.
* :mod:`eval_libero.vla_eval.server` — :class:`~eval_libero.vla_eval.server.SGACModelServer`, a vla-eval
  ``PredictModelServer`` that serves a LeRobot checkpoint (or a built-in policy) with one of the harness's
  methods (``sg+ac``, ``ac``, ``sg``, ``ol``, ...), the executor running on the server, one driver per episode.

Configs: ``configs/vla_eval/`` (docs/eval_libero.md, section "vla-eval"). This package sits above the run engine
(``tests/test_layers.py``): nothing below it imports it, and it imports vla-eval only here.
"""
