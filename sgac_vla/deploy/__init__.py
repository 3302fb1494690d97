"""Deploying SG + AC LeRobot policies on real arms (SO-100 / SO-101) through LeRobot 0.7's own loops.

=======================================  ===============================================================
:mod:`sgac_vla.deploy.engine`            ``lerobot-rollout --inference.type=sgac``: SG + the executor as a
                                         LeRobot inference engine (clamp, non-finite refusal, timing)
:mod:`sgac_vla.deploy.remote`            remote inference on LeRobot's protocol: ``sgac-policy-server``
                                         (guided chunks), ``--inference.type=sgac_remote`` (the robot side's
                                         merges through the library's ``ChunkDriver``)
:mod:`sgac_vla.deploy.rollout`           ``sgac-rollout``: guided chunks under LeRobot's RTC engine (and sync)
:mod:`sgac_vla.deploy.guard`             the policy server's inbound messages decoded first within limits
                                         derived from the served features (``--guard.*``)
:mod:`sgac_vla.deploy.flags`             the guidance / executor / clamp flags all of them share
:mod:`sgac_vla.deploy.safety`            clamp to the dataset's action range; non-finite actions refused
:mod:`sgac_vla.deploy.timing`            achieved control Hz and policy latency p50 / p95
:mod:`sgac_vla.deploy.steps`             the clamp and the tick as LeRobot robot-action pipeline steps
:mod:`sgac_vla.deploy.guidance_trace`    which chunks were guided (velocity / ε and activation traces)
=======================================  ===============================================================

The submodules import LeRobot; importing this package does not.
"""
