"""Training the built-in policies: ``generate_demos`` / ``recorder`` (scripted-expert demonstrations as a local
LeRobotDataset), ``train_default_policy`` (the shipped DiffusionPolicies and their weak models), ``camera_demos`` /
``camera_policy`` / ``train_camera_policy`` (camera demonstrations replayed from those, and the SmolVLA trained on
them) and ``ship`` (a trained checkpoint and its early snapshot copied into ``eval_libero/assets/``)."""
