#!/usr/bin/env bash
# System libraries the Python wheels need: open3d's wheel links against Debian's libusb-1.0-0.
set -euo pipefail
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing libusb-1.0-0 (needed by open3d) with apt-get"
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
else
    echo "error: open3d needs the system library libusb-1.0 (Debian package libusb-1.0-0)." >&2
    echo "       install it with:  sudo apt-get install libusb-1.0-0   then rerun make." >&2
    exit 1
fi
