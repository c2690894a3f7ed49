# The landmark of the paper's Figure 1: a corner on the lower border of the obstacle beside
# robot 1's corridor. Every robot senses it within 6 m, with a fix of 0.5 m² per axis.
landmarks:
  - {x: 62, y: 33}
sensing: {range: 6.0, cov: [0.5, 0.0, 0.5]}
