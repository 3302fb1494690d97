# Push-T at the checkpoint's own sampler, DDIM-10 (the policy's config), every other setting as pusht_table1:
# the shipped default executor at its defaults (ac: tau -1, blend 0.5, a query every 2nd step), OL (h = 8) and CL.
policy:
  ddim_steps: 10
run:
  benchmark: pusht
  tasks: [0]
