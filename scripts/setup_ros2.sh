#!/usr/bin/env bash
# ROS 2 (Kilted, from PyPI wheels: rclpy with Fast DDS, std/sensor/geometry/nav messages,
# std_srvs) for cloudvslam's ROS 2 nodes and tests, in the project's venv; no setup file to
# source. `scripts/setup_ros2.sh jazzy` installs ROS 2 Jazzy's wheels instead (locked by
# constraints-jazzy.txt); one venv holds one ROS 2 distribution.
#
# tf2_msgs has no wheel: scripts/build_ros2_messages.sh builds it from share/ros2_messages/ with
# the rosidl generator wheels (build-time wheels in the same extras) into the venv.
#
# Idempotent. The wheels install Python packages named like ROS 1's Debian ones (std_msgs,
# sensor_msgs, ...); both work in one venv because cloudvslam imports ROS 1's explicitly from
# Debian's folder (cloudvslam.ros.ros1) and keeps ROS 2 processes off that folder
# (cloudvslam.ros2.rclpy_imports). The checks below run each in its own process.
set -euo pipefail
cd "$(dirname "$0")/.."

case "${1:-}" in
  -h | --help)
    echo "usage: scripts/setup_ros2.sh [kilted|jazzy]"
    echo "  installs ROS 2's wheels (Kilted, the default, or Jazzy) into .venv and builds the"
    echo "  message packages that have no wheel (scripts/build_ros2_messages.sh)"
    exit 0 ;;
esac
python=.venv/bin/python
if [ ! -x "$python" ]; then
  echo "no $python; run scripts/setup.sh first" >&2
  exit 1
fi
distro=${1:-kilted}
case "$distro" in
  kilted) "$python" -m pip install --quiet -e ".[ros2]" -c constraints.txt ;;
  jazzy) "$python" -m pip install --quiet -e ".[ros2-jazzy]" -c constraints-jazzy.txt ;;
  *) echo "usage: scripts/setup_ros2.sh [kilted|jazzy]" >&2; exit 2 ;;
esac
# The message packages without a wheel (tf2_msgs), built with the wheels' rosidl generators.
if ! scripts/build_ros2_messages.sh "$distro"; then
  echo "scripts/setup_ros2.sh: building the ROS 2 message packages failed (above)" >&2
  exit 1
fi

"$python" - <<'PY'
import subprocess
import sys

ros2 = subprocess.run(
    [sys.executable, "-c", "from cloudvslam.ros2 import rclpy_imports as r; "
     "print(r.rclpy.__file__, r.TFMessage is not None)"],
    capture_output=True, text=True,
)
if ros2.returncode != 0:
    sys.exit(f"ROS 2 is not importable from the venv:\n{ros2.stderr}")
path, has_tf = ros2.stdout.split()
if has_tf != "True":
    sys.exit(
        "tf2_msgs (built by scripts/build_ros2_messages.sh) is not usable from the venv: "
        "cloudvslam.ros2.rclpy_imports.TFMessage is None"
    )
print(f"ROS 2 importable from the venv (rclpy {path}; tf2_msgs: True)")
ros1 = subprocess.run(
    [sys.executable, "-c", "from cloudvslam.ros import ros1; print(ros1.rospy.__file__)"],
    capture_output=True, text=True,
)
if ros1.returncode == 0:
    print(f"ROS 1 still importable beside it ({ros1.stdout.strip()})")
else:
    print(f"ROS 1 is not importable (run scripts/setup_ros.sh for it): {ros1.stderr.strip()[-200:]}")
PY
