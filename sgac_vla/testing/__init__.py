"""Test fixtures, labelled as such: real models at toy size and in-process hardware, built offline.

The test suite and the benchmarks import them from here (nothing reaches into ``tests/``); none of it is
used by the library itself.

==========================================  ====================================================================
:mod:`sgac_vla.testing.lerobot_policies`    LeRobot's π0, π0.5, SmolVLA and DiffusionPolicy at toy size, random
                                            weights; :func:`~sgac_vla.testing.lerobot_policies.make_batch`
:mod:`sgac_vla.testing.oft_standin`         :class:`~sgac_vla.testing.oft_standin.OFTStandIn`, OpenVLA-OFT's
                                            layout and ``predict_action`` convention on the reference VLA
:mod:`sgac_vla.testing.so101_policies`      tiny SO-101 π0 / DiffusionPolicy checkpoints with dataset stats
:mod:`sgac_vla.testing.so_hardware`         a fake Feetech bus and camera under LeRobot's real ``SOFollower``
:mod:`sgac_vla.testing.patcher`             the ``Patcher`` protocol (``monkeypatch`` or a ``PatchSet``)
==========================================  ====================================================================

Submodules import LeRobot / transformers; importing this package does not.
"""
