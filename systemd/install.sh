#!/usr/bin/env bash
# Install rnav as a systemd service on a Jetson (JetPack 6, Ubuntu 22.04, Python 3.10).
#
#   sudo systemd/install.sh [TORCH_WHEEL]
#
# TORCH_WHEEL: NVIDIA's PyTorch wheel for JetPack 6 (from the Jetson AI Lab index or
# developer.download.nvidia.com, e.g. torch-2.5.0a0+872d972e41.nv24.08-cp310-cp310-linux_aarch64.whl).
# A plain `pip install torch` on the Jetson gets a CPU-only build: the depth network then
# runs on the CPU (use backend: onnx with onnxruntime-gpu instead, see README).
set -euo pipefail
PREFIX=/opt/rnav
SRC="$(cd "$(dirname "$0")/.." && pwd)"
TORCH_WHEEL="${1:-}"

[ "$(id -u)" -eq 0 ] || { echo "run as root (sudo)" >&2; exit 1; }
command -v python3 >/dev/null || { echo "python3 is missing" >&2; exit 1; }

apt-get install -y -q libusb-1.0-0 python3-venv gcc >/dev/null
id rnav >/dev/null 2>&1 || useradd --system --home /var/lib/rnav --shell /usr/sbin/nologin rnav
usermod -aG video,plugdev,dialout rnav

mkdir -p "$PREFIX" /etc/rnav /var/lib/rnav/cache /var/lib/rnav/models
rsync -a --delete --exclude .venv --exclude out --exclude .git "$SRC/" "$PREFIX/"
python3 -m venv "$PREFIX/.venv"
"$PREFIX/.venv/bin/pip" install -q --upgrade pip
if [ -n "$TORCH_WHEEL" ]; then
  "$PREFIX/.venv/bin/pip" install -q "$TORCH_WHEEL"
fi
# Without the constraints file: torch (if installed above) already satisfies rnav's range.
# With the viz extra: rnav serve can stream a flight to the operator's rerun viewer (viz.rerun).
"$PREFIX/.venv/bin/pip" install -q -e "$PREFIX[viz]"
[ -f /etc/rnav/jetson.yaml ] || cp "$PREFIX/config/jetson.yaml" /etc/rnav/jetson.yaml
if ! grep -q "token" /etc/rnav/jetson.yaml; then
  echo "note: the service binds to 127.0.0.1 only; to bind elsewhere add service.token (16+ chars) to /etc/rnav/jetson.yaml"
fi

install -m 0644 "$SRC/systemd/99-realsense-libusb.rules" /etc/udev/rules.d/99-realsense-libusb.rules
udevadm control --reload-rules && udevadm trigger || true

chown -R rnav:rnav /var/lib/rnav
install -m 0644 "$SRC/systemd/rnav.service" /etc/systemd/system/rnav.service
systemctl daemon-reload
systemctl enable --now rnav.service
echo "rnav installed; logs: journalctl -u rnav -f; status: curl -s http://127.0.0.1:8750/status"
