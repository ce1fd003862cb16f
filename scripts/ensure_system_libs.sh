#!/usr/bin/env bash
# System packages scanmatch and its tests need from Debian; quick when they are there already.
# - libusb-1.0-0: Open3D's wheel links against it; Debian images often lack it (required).
# - chromium: the headless browser the viewer tests drive through Playwright (optional: without it
#   those tests are skipped with a message). No recommended packages: the browser alone is enough.
set -euo pipefail
missing=()
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    missing+=(libusb-1.0-0)
fi
if ! command -v chromium >/dev/null 2>&1; then
    missing+=(chromium)
fi
if [ "${#missing[@]}" = "0" ]; then
    exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "installing ${missing[*]} (Debian packages: open3d needs libusb, the viewer tests chromium)"
    export DEBIAN_FRONTEND=noninteractive
    if ! apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null 2>&1; then
        apt-get update -qq >/dev/null 2>&1 || true
        apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
    fi
elif [[ " ${missing[*]} " == *" libusb-1.0-0 "* ]]; then
    echo "open3d needs the system library libusb-1.0; run:  sudo apt-get install -y libusb-1.0-0" >&2
    exit 1
else
    echo "note: the viewer tests need chromium (sudo apt-get install -y chromium); they are skipped without it" >&2
fi
