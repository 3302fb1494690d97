# Push-T: BID as BID's own evaluation script runs it (eval_bid.sh: 15 samples, 3 modes, decay 0.5, open loop h = 8),
# DDIM-30 as the paper's arms. Added to the plan after the study's first records, for fidelity to BID's published runs
# (the harness's default coherence decay is 0.99); the pre-registered bid arm stays in the study unchanged.
policy:
  ddim_steps: 30
methods:
  bid: {beta: 0.5}
run:
  benchmark: pusht
  tasks: [0]
