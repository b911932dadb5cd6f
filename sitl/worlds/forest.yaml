# The default world: a random forest of poles in the corridor of the default mission
# (take-off at the origin, goal 30 m north at 1.5 m). Medium density (0.1 trees per m^2).
name: forest
description: random poles, 0.1 per m^2, radii 0.1-0.4 m, between 4 m and 27 m north
obstacles:
  - type: forest
    seed: 7
    density_per_m2: 0.1
    radius_m: [0.1, 0.4]
    region: {north_m: [4.0, 27.0], east_m: [-8.0, 8.0]}
    height_m: 6.0
    min_gap_m: 1.2
    keep_clear: [[0.0, 0.0, 3.0], [30.0, 0.0, 2.5]]
