# rnav through MAVSDK against a simulated autopilot (`rnav mock-px4` or PX4 SITL) on this
# machine, with the pose-rendering mock camera (`rnav fly --camera mock --world W`).
drivers:
  flight_controller: mavsdk
  camera: mock
  mavsdk:
    address: "udpin://0.0.0.0:14540"
    setpoint_mode: rates
    ground_truth: true  # the pose camera renders from the simulator's truth (HIL_STATE_QUATERNION)
perception:
  depth_net:
    backend: simulated
