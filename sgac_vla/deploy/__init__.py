"""Deploying SG + AC LeRobot policies on real arms (SO-100 / SO-101) through LeRobot 0.6.1's own loops.

=======================================  ===============================================================
:mod:`sgac_vla.deploy.rollout`           ``sgac-rollout``: ``lerobot-rollout`` (sync / RTC) + ``--sgac.*``
:mod:`sgac_vla.deploy.async_server`      gRPC ``policy_server`` with per-client SG, ``robot_client`` with AC
:mod:`sgac_vla.deploy.safety`            clamp to the dataset's action range, with clamp counts
:mod:`sgac_vla.deploy.timing`            achieved control Hz and policy latency p50 / p95
:mod:`sgac_vla.deploy.steps`             the clamp and the tick as LeRobot robot-action pipeline steps
:mod:`sgac_vla.deploy.guidance_trace`    which chunks were guided (velocity / ε and activation traces)
=======================================  ===============================================================

The submodules import LeRobot; importing this package does not.
"""
