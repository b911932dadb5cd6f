name: crossing
description: >-
  people crossing the corridor of the default mission (30 m north at 1.5 m, 3 m/s), timed to
  meet the vehicle; cylinders of a person's size at 1-1.5 m/s (moving obstacles, rnav sim only)
obstacles:
  - {type: cylinder, north_m: 10.0, east_m: 5.0, radius_m: 0.28, height_m: 1.8,
     motion: {type: linear, velocity_m_s: [0.0, -1.2, 0.0], start_s: 1.5}}
  - {type: cylinder, north_m: 18.0, east_m: -6.0, radius_m: 0.25, height_m: 1.8,
     motion: {type: linear, velocity_m_s: [0.0, 1.4, 0.0], start_s: 4.0}}
  - {type: cylinder, north_m: 24.0, east_m: 4.0, radius_m: 0.3, height_m: 1.8,
     motion: {type: linear, velocity_m_s: [0.0, -1.0, 0.0], start_s: 6.5}}
