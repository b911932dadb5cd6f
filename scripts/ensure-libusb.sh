#!/usr/bin/env bash
# pyrealsense2 needs libusb-1.0 to import. Install Debian's package when it is missing.
set -euo pipefail
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  exit 0
fi
echo "libusb-1.0-0 is missing (pyrealsense2 needs it); installing it with apt-get" >&2
if [ "$(id -u)" -eq 0 ]; then SUDO=""; else SUDO="sudo"; fi
if ! $SUDO apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1; then
  $SUDO apt-get update -q >/dev/null
  $SUDO apt-get install -y -q libusb-1.0-0 >/dev/null
fi
