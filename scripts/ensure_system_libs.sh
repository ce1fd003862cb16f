#!/usr/bin/env bash
# Open3D's wheel links against libusb-1.0; Debian images often lack it.
set -euo pipefail
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "installing libusb-1.0-0 (needed by open3d)"
    if ! apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1; then
        apt-get update -qq >/dev/null 2>&1 || true
        apt-get install -y -qq libusb-1.0-0 >/dev/null
    fi
else
    echo "open3d needs the system library libusb-1.0; run:  sudo apt-get install -y libusb-1.0-0" >&2
    exit 1
fi
