# Push-T: the library's shipped default executor (ac at its defaults: tau -1, blend 0.5, a query every 2nd step),
# DDIM-30 as the paper's arms.
policy:
  ddim_steps: 30
run:
  benchmark: pusht
  tasks: [0]
