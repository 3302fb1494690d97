# The paper's adaptive chunking for `ac` and `sg+ac`: a query every control step, keep the queue while
# cos(queue[0], new[0]) >= 0.97 (appending the new chunk's last action), else replace it. The methods' defaults
# are the shipped rule instead (tau -1, blend 0.5, period 2: docs/adaptive_rules.md).
# sgac-eval --config configs/paper_ac.yaml --methods ac sg+ac
methods:
  ac: {tau: 0.97, blend: null, period: 1}
  sg+ac: {tau: 0.97, blend: null, period: 1}
