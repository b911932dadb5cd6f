# Poles standing on and near the straight line to the goal: the vehicle must weave.
name: poles
description: a slalom of poles on the direct line, 0.15-0.3 m radius
obstacles:
  - {type: cylinder, north_m: 6.0, east_m: 0.0, radius_m: 0.2, height_m: 5.0}
  - {type: cylinder, north_m: 10.0, east_m: 0.8, radius_m: 0.15, height_m: 5.0}
  - {type: cylinder, north_m: 13.0, east_m: -0.9, radius_m: 0.25, height_m: 5.0}
  - {type: cylinder, north_m: 16.0, east_m: 0.2, radius_m: 0.3, height_m: 5.0}
  - {type: cylinder, north_m: 19.5, east_m: -2.0, radius_m: 0.2, height_m: 5.0}
  - {type: cylinder, north_m: 20.0, east_m: 1.8, radius_m: 0.2, height_m: 5.0}
  - {type: cylinder, north_m: 24.0, east_m: -0.3, radius_m: 0.2, height_m: 5.0}
