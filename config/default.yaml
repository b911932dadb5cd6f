# Profile of the real vehicle (`rnav fly`, `rnav serve`) on a development machine:
# MAVSDK to PX4 (SITL or hardware) on udpin://0.0.0.0:14540 and a RealSense D435i.
# The depth network needs a local checkpoint: see README "Depth network weights".
drivers:
  flight_controller: mavsdk
  camera: realsense
  mavsdk:
    address: "udpin://0.0.0.0:14540"
    setpoint_mode: rates
perception:
  depth_net:
    backend: none
