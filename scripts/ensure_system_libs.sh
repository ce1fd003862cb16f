#!/usr/bin/env bash
# System packages scanmatch and its tests need from Debian; quick when they are there already.
# - libusb-1.0-0: Open3D's wheel links against it; Debian images often lack it (required).
# - chromium: the headless browser the viewer tests drive through Playwright (optional: without it
#   those tests are skipped with a message). No recommended packages: the browser alone is enough.
set -euo pipefail

# apt_install PACKAGE...: install as root, updating the package lists once if the first try fails.
apt_install() {
    export DEBIAN_FRONTEND=noninteractive
    if ! apt-get install -y -qq --no-install-recommends "$@" >/dev/null 2>&1; then
        apt-get update -qq >/dev/null 2>&1 || true
        apt-get install -y -qq --no-install-recommends "$@" >/dev/null
    fi
}

can_install=false
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    can_install=true
fi

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    if $can_install; then
        echo "installing libusb-1.0-0 (needed by open3d)"
        apt_install libusb-1.0-0
    else
        echo "open3d needs the system library libusb-1.0; run:  sudo apt-get install -y libusb-1.0-0" >&2
        exit 1
    fi
fi

if ! command -v chromium >/dev/null 2>&1; then
    if $can_install; then
        echo "installing chromium (for the viewer tests)"
        apt_install chromium || echo "note: chromium could not be installed; the viewer tests will be skipped" >&2
    else
        echo "note: the viewer tests need chromium (sudo apt-get install -y chromium); they are skipped without it" >&2
    fi
fi
