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
# If rnav dies in flight, the autopilot flies its last setpoint for COM_OF_LOSS_T before its
# failsafe holds: rnav checks it before arming and sets 0.3 s (PX4's default is 1 s);
# `params: require` refuses to fly instead of writing the parameter.
autopilot:
  params: set
  offboard_loss_timeout_s: 0.3
