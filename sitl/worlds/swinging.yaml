name: swinging
description: >-
  a bar swinging across the default mission's line on a 2.5 m pendulum (40 deg, 4 s period),
  a pole beside it (moving obstacles, rnav sim only)
obstacles:
  - {type: box, north_m: 15.0, east_m: 0.0, down_m: -1.5, size_m: [0.3, 0.3, 1.2],
     motion: {type: pendulum, pivot_m: [15.0, 0.0, -4.0], length_m: 2.5, amplitude_deg: 40.0,
              period_s: 4.0, axis_deg: 90.0}}
  - {type: cylinder, north_m: 22.0, east_m: -1.0, radius_m: 0.2, height_m: 5.0}
