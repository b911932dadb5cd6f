# Fly between the posts and under the crossbar of a goal (3 m wide, 2.2 m high, at 15 m
# north), with a pole on the line before it.
name: soccer_goal
description: a small goal to fly through (posts 3 m apart, crossbar at 2.2 m) behind a pole
obstacles:
  - {type: cylinder, north_m: 8.0, east_m: 0.1, radius_m: 0.15, height_m: 4.0}
  - {type: cylinder, north_m: 15.0, east_m: -1.5, radius_m: 0.06, height_m: 2.2}
  - {type: cylinder, north_m: 15.0, east_m: 1.5, radius_m: 0.06, height_m: 2.2}
  - {type: box, north_m: 15.0, east_m: 0.0, down_m: -2.2, size_m: [0.12, 3.12, 0.12]}
  - {type: cylinder, north_m: 22.0, east_m: -4.0, radius_m: 0.3, height_m: 6.0}
  - {type: cylinder, north_m: 22.0, east_m: 4.0, radius_m: 0.3, height_m: 6.0}
