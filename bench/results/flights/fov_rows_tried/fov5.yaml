# Profile of `rnav sim`: the built-in simulator (mock drone, mock camera), the simulated
# depth network, the D435i artefacts on. Anything not named keeps its documented default
# (see app/settings.py).
drivers:
  flight_controller: mock
  camera: mock
perception:
  depth_net:
    backend: simulated
nmpc:
  fov_margin_deg: 5.0
