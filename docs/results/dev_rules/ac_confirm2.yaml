# Confirm before switching: two samples per step; keep when either agrees, else take the one nearest the plan.
methods:
  ac: {confirm: 2}
