# The default mission: climb to 1.5 m above the take-off point, fly 30 m north at 3 m/s
# through the world's obstacles, land. Coordinates are local NED (down = -altitude).
name: default
takeoff_altitude_m: 1.5
cruise_speed_m_s: 3.0
accel_max_m_s2: 4.0
waypoints:
  - {north_m: 30.0, east_m: 0.0, down_m: -1.5}
end: land
goal_radius_m: 1.0
geofence: {max_distance_m: 60.0, max_altitude_m: 6.0, min_altitude_m: 0.5}
