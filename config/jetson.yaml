# Profile of the Jetson Orin NX companion computer (JetPack 6): serial link to the flight
# controller, RealSense D435i, Depth Anything V2 ViT-S exported to ONNX and run by
# onnxruntime-gpu with TensorRT / CUDA (systemd/install.sh sets this up).
drivers:
  flight_controller: mavsdk
  camera: realsense
  mavsdk:
    address: "serial:///dev/ttyTHS1:921600"
    setpoint_mode: rates
perception:
  depth_net:
    backend: onnx
    weights: /var/lib/rnav/models/depth_anything_v2_vits_420x238.onnx
    onnx_providers: [TensorrtExecutionProvider, CUDAExecutionProvider, CPUExecutionProvider]
    deadline_ms: 40.0
nmpc:
  cache_dir: /var/lib/rnav/cache
service:
  bind_host: 127.0.0.1
  port: 8750
  data_dir: /var/lib/rnav/data
  abort_action: land
# If rnav dies in flight, the autopilot flies its last setpoint for COM_OF_LOSS_T before its
# failsafe holds: rnav checks it before arming and sets 0.3 s (PX4's default is 1 s);
# `params: require` refuses to fly instead of writing the parameter.
autopilot:
  params: set
  offboard_loss_timeout_s: 0.3
# A live view of each flight on the operator's machine (off: run `rerun` there, then set its
# address): images at 2 Hz, steps at 10 Hz (README, "See a flight": what the link carries).
viz:
  rerun: null  # e.g. "rerun+http://192.168.1.20:9876/proxy"
  frame_hz: 2.0
  step_hz: 10.0
