#!/usr/bin/env bash
# ROS 1 (Noetic generation, as Debian 12 packages it) for cloudvslam's ROS nodes and tests.
#
# Idempotent: installs the Debian packages when missing (as root, or through sudo), then makes
# them importable from the project's venv with a .pth file that APPENDS Debian's dist-packages
# to sys.path, so that the venv's numpy and OpenCV stay in front of Debian's. The ROS 1 message
# packages are imported from Debian's folder explicitly (cloudvslam.ros.ros1), so the ROS 2
# wheels of the same names (scripts/setup_ros2.sh) can sit in the same venv. Without root or
# sudo it prints what to install and exits 0, so that non-ROS users can still set up.
set -euo pipefail
cd "$(dirname "$0")/.."

case "${1:-}" in
  "") ;;
  -h | --help)
    echo "usage: scripts/setup_ros.sh"
    echo "  installs ROS 1 from Debian packages when missing (root or sudo), then makes it"
    echo "  importable from .venv; without root or sudo it says what to install and exits 0"
    exit 0 ;;
  *) echo "scripts/setup_ros.sh: unknown option $1; nothing was installed (see --help)." >&2
    exit 2 ;;
esac

packages=(ros-core python3-rospy python3-sensor-msgs python3-geometry-msgs python3-nav-msgs
  python3-std-msgs python3-tf2-msgs)
python=.venv/bin/python
pth_name=cloudvslam-ros-debian.pth
debian_site=/usr/lib/python3/dist-packages

missing=()
for package in "${packages[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$package")
  fi
done

if [ "${#missing[@]}" -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    as_root=()
  elif command -v sudo >/dev/null && sudo -n true 2>/dev/null; then
    as_root=(sudo)
  else
    echo "ROS 1 is not installed and this user cannot install it. To use cloudvslam's ROS nodes:"
    echo "  sudo apt-get update && sudo apt-get install -y --no-install-recommends ${missing[*]}"
    echo "  then run scripts/setup_ros.sh again."
    exit 0
  fi
  echo "installing ${missing[*]}"
  "${as_root[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${as_root[@]}" apt-get install -y -qq --no-install-recommends \
    "${missing[@]}" >/dev/null
fi

if [ ! -x "$python" ]; then
  echo "no $python; run scripts/setup.sh first" >&2
  exit 1
fi
site=$("$python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
# A .pth line that is a path is appended to sys.path after the venv's own site-packages.
echo "$debian_site" > "$site/$pth_name"

"$python" - <<'PY'
import sys

import cv2
import numpy

venv = sys.prefix
for module in (numpy, cv2):
    if not module.__file__.startswith(venv):
        sys.exit(f"{module.__name__} comes from {module.__file__}, not the venv: check the .pth")
# rospy and the message packages as the nodes import them: from Debian's folder, in front of
# any ROS 2 wheel of the same name (cloudvslam.ros.ros1).
from cloudvslam.ros import ros1  # noqa: F401

print(f"ROS 1 importable from the venv (numpy {numpy.__version__}, OpenCV {cv2.__version__})")
PY
command -v roscore >/dev/null || { echo "roscore is not on PATH" >&2; exit 1; }
