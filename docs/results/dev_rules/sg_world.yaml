# Self-guidance whose negative shifts only the world (object poses) one step back; the robot state stays current.
methods:
  sg: {keys: [observation.environment_state]}
