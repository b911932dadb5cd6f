# An indoor hall: cuboids on the floor, a room divider with a gap, a bar hanging from the
# ceiling, and the hall's side walls.
name: indoor
description: cuboids, a room divider with a 2.5 m opening, a hanging bar, side walls
obstacles:
  - {type: box, north_m: 15.0, east_m: -7.0, down_m: -2.5, size_m: [34.0, 0.2, 5.0]}
  - {type: box, north_m: 15.0, east_m: 7.0, down_m: -2.5, size_m: [34.0, 0.2, 5.0]}
  - {type: box, north_m: 6.0, east_m: 0.3, down_m: -1.0, size_m: [0.8, 1.0, 2.0], yaw_deg: 15}
  - {type: box, north_m: 10.0, east_m: -2.5, down_m: -0.75, size_m: [1.0, 1.5, 1.5]}
  - {type: box, north_m: 14.0, east_m: -3.85, down_m: -1.5, size_m: [0.1, 5.7, 3.0]}
  - {type: box, north_m: 14.0, east_m: 3.85, down_m: -1.5, size_m: [0.1, 5.7, 3.0]}
  - {type: box, north_m: 19.0, east_m: 0.0, down_m: -1.9, size_m: [0.1, 4.0, 0.1]}
  - {type: box, north_m: 23.0, east_m: 1.0, down_m: -1.0, size_m: [1.2, 1.2, 2.0], yaw_deg: -20}
  - {type: sphere, north_m: 26.0, east_m: -1.2, down_m: -1.6, radius_m: 0.4}
