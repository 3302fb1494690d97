# The cheap probe (x̂₀ after 2 of 10 DDIM steps) with keeps that append nothing: the plan runs down and is
# replaced when a chunk disagrees or when it has run out.
methods:
  ac: {probe: 2, append: false, tau: 0.97, blend: null, period: 1}
