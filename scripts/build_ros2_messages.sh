#!/usr/bin/env bash
# Build the ROS 2 message packages that have no wheel (share/ros2_messages/: tf2_msgs with
# TFMessage) with the venv's ament_cmake and rosidl wheels, and install them into the venv the
# way the message wheels are laid out: C libraries in .venv/lib (which the wheels' loader hook,
# ros_wheels_bootstrapper, puts on the library path of every venv Python process), the Python
# package in site-packages, the type description and ament index in .venv/share. So
# `from tf2_msgs.msg import TFMessage` works in any venv process, with nothing to source.
#
#     scripts/build_ros2_messages.sh [kilted|jazzy]
#
# The distribution must be the one scripts/setup_ros2.sh installed into .venv (it calls this).
# Idempotent: skips when the installed build came from the same sources, wheels and script.
# Needs cmake and a C/C++ compiler (installed with apt-get when run as root).
set -euo pipefail
script=$(realpath "$0")
cd "$(dirname "$script")/.."

distro=${1:-kilted}
case "$distro" in
  kilted | jazzy) ;;
  -h | --help)
    echo "usage: scripts/build_ros2_messages.sh [kilted|jazzy]"
    echo "  builds the ROS 2 message packages that have no wheel (tf2_msgs) into .venv, for"
    echo "  the distribution scripts/setup_ros2.sh installed there (it calls this)"
    exit 0 ;;
  *) echo "usage: scripts/build_ros2_messages.sh [kilted|jazzy]" >&2; exit 2 ;;
esac
python=.venv/bin/python
if [ ! -x "$python" ]; then
  echo "no $python; run scripts/setup.sh first" >&2
  exit 1
fi
prefix=$("$python" -c 'import sys; print(sys.prefix)')
wheels=$("$python" -m pip list --format=freeze 2>/dev/null | grep -i '^ros-' | LC_ALL=C sort -f)
# Jazzy's wheels (ros-jazzy-*) stand on ros-* wheels of Jazzy's versions: ros-jazzy-rclpy
# tells the two distributions apart.
installed=none
grep -qi '^ros-rclpy==' <<<"$wheels" && installed=kilted
grep -qi '^ros-jazzy-rclpy==' <<<"$wheels" && installed=jazzy
if [ "$installed" != "$distro" ]; then
  echo "the venv has ROS 2 $installed, not $distro; run scripts/setup_ros2.sh $distro" >&2
  exit 1
fi

# cmake, a C and a C++ compiler: Debian's, installed when missing and run as root.
ensure_toolchain() {
  local missing=()
  command -v cmake >/dev/null || missing+=(cmake)
  command -v cc >/dev/null || missing+=(gcc)
  command -v c++ >/dev/null || missing+=(g++)
  [ "${#missing[@]}" -eq 0 ] && return 0
  if [ "$(id -u)" != 0 ]; then
    echo "building the ROS 2 messages needs: sudo apt-get install ${missing[*]}" >&2
    return 1
  fi
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
    --no-install-recommends "${missing[@]}" >/dev/null
}

# Configure, build and install one package (source folder, build folder, install prefix).
# Only the venv is searched for packages: a sourced ROS installation must not leak in. (Called
# in an `if`, where `set -e` does not act: each step returns its failure itself.)
build_package() {
  local source=$1 build=$2 prefix=$3 generator=()
  local package
  package=$(basename "$source")
  command -v ninja >/dev/null && generator=(-G Ninja)
  local venv_env=(env -u CMAKE_PREFIX_PATH AMENT_PREFIX_PATH="$prefix" PATH="$prefix/bin:$PATH")
  rm -rf "$build"
  "${venv_env[@]}" cmake -S "$source" -B "$build" "${generator[@]}" \
    -DCMAKE_BUILD_TYPE=Release -DBUILD_TESTING=OFF \
    -DCMAKE_INSTALL_PREFIX="$prefix" -DCMAKE_PREFIX_PATH="$prefix" \
    -DPython3_EXECUTABLE="$prefix/bin/python" -DPYTHON_EXECUTABLE="$prefix/bin/python" \
    || return 1
  "${venv_env[@]}" cmake --build "$build" --parallel "$(nproc)" || return 1
  cmake --install "$build" || return 1
  # Every message type, imported with its C type support in a new process, as a node does.
  "$prefix/bin/python" - "$package" <<'PY' || return 1
import importlib
import sys

import rclpy  # noqa: F401  (a node's process has rclpy loaded first)

module = importlib.import_module(f"{sys.argv[1]}.msg")
types = [value for value in vars(module).values() if hasattr(type(value), "__import_type_support__")]
if not types:
    sys.exit(f"{module.__name__} has no message types")
for message_type in types:
    type(message_type).__import_type_support__()
print("imported", ", ".join(f"{module.__name__}.{t.__name__}" for t in types))
PY
}

build_root=build/ros2_messages/$distro
mkdir -p "$build_root"
status=0
for source in share/ros2_messages/*/; do
  package=$(basename "$source")
  # Everything that changes the build output: the package's files, this script, the
  # distribution, the ROS wheels (generators and the messages it depends on), the interpreter.
  inputs=$({
    echo "$distro"
    "$python" -c 'import sys; print(sys.version)'
    echo "$wheels"
    sha256sum < "$script"
    find "$source" -type f -print0 | LC_ALL=C sort -z | xargs -0 sha256sum
  } | sha256sum | cut -d' ' -f1)
  stamp=$prefix/share/$package/cloudvslam-build-inputs.sha256
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$inputs" ]; then
    echo "$package: up to date in $prefix"
    continue
  fi
  ensure_toolchain
  rm -f "$stamp"
  start=$SECONDS
  log=$build_root/$package.log
  if ! build_package "$source" "$build_root/$package" "$prefix" >"$log" 2>&1; then
    echo "$package: the build failed (ROS 2 $distro); its first errors and last lines ($log):" >&2
    grep -i -m 5 -E 'error|exception' "$log" >&2 || true
    echo "..." >&2
    tail -n 15 "$log" >&2
    status=1
    continue
  fi
  echo "$inputs" > "$stamp"
  echo "$package: built and installed into $prefix in $((SECONDS - start)) s (log: $log)"
done
exit "$status"
