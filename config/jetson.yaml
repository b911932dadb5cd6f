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
    weights: /var/lib/rnav/models/depth_anything_v2_vits_322x238.onnx
    onnx_providers: [TensorrtExecutionProvider, CUDAExecutionProvider, CPUExecutionProvider]
    deadline_ms: 40.0
nmpc:
  cache_dir: /var/lib/rnav/cache
service:
  bind_host: 127.0.0.1
  port: 8750
  data_dir: /var/lib/rnav/data
  abort_action: land
