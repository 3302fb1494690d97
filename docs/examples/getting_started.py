"""Getting started: a LeRobot DiffusionPolicy with self-guidance and adaptive chunking, on the CPU, in seconds."""

from sgac_vla.diffusion import SGACPolicy
from sgac_vla.testing.lerobot_policies import make_batch, make_tiny_diffusion

policy = make_tiny_diffusion()  # a real LeRobot DiffusionPolicy (random weights): state 4-d, action 3-d
sgac = SGACPolicy(policy, w=1.0, executor="ac")  # self-guided, driven by the shipped adaptive-chunking rule
sgac.reset()  # a new episode: the first guided call has no past observation yet, so it is the plain policy
for step in range(4):
    action = sgac.select_action(make_batch(policy, batch_size=2, seed=step))  # 2 environments -> (2, 3)
    trace = sgac.executor.trace[-1]  # what the executor did at this control step, per row
    print(f"step {step}: action {tuple(action.shape)}, new chunk merged: {trace.queried.tolist()}")
sgac.remove()  # the policy is exactly as before
