"""Training the built-in policy: ``generate_demos`` / ``recorder`` (scripted-expert demonstrations as a local
LeRobotDataset) and ``train_default_policy`` (the shipped DiffusionPolicy and its weak model)."""
