drivers:
  flight_controller: mock
  camera: mock
perception:
  depth_net:
    backend: simulated
  completion:
    rel_median_px: 0
