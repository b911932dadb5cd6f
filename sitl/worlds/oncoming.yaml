name: oncoming
description: >-
  a sphere (another drone, a ball) flying at the vehicle along the default mission's line at
  2.5 m/s, at its altitude (moving obstacles, rnav sim only)
obstacles:
  - {type: sphere, north_m: 27.0, east_m: 0.2, down_m: -1.5, radius_m: 0.35,
     motion: {type: linear, velocity_m_s: [-2.5, 0.0, 0.0], start_s: 2.0}}
