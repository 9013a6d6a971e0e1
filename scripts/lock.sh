#!/usr/bin/env bash
# Refresh constraints.txt, the exact versions that scripts/setup.sh (and so .ci/run) installs:
# a fresh venv gets the newest releases that pyproject.toml allows (every extra the tests use),
# and their versions are written down. `scripts/lock.sh jazzy` does the same for
# constraints-jazzy.txt, the set with ROS 2 Jazzy instead of Kilted (`setup.sh --ros2 jazzy`).
# Run it on purpose, then run the tests and commit the file with what changed:
#
#     scripts/lock.sh && scripts/setup.sh --test && .venv/bin/python -m pytest
set -euo pipefail
cd "$(dirname "$0")/.."

case "${1:-kilted}" in
  -h | --help)
    echo "usage: scripts/lock.sh [kilted|jazzy]"
    echo "  refreshes constraints.txt (or constraints-jazzy.txt) with the newest versions"
    echo "  pyproject.toml allows, resolved in a scratch venv; run it on purpose, then the tests"
    exit 0 ;;
  kilted) extras="test,bench"; out=constraints.txt ;;
  jazzy) extras="test-tools,bench,ros2-jazzy,viz"; out=constraints-jazzy.txt ;;
  *) echo "usage: scripts/lock.sh [kilted|jazzy]" >&2; exit 2 ;;
esac
python=${PYTHON:-python3}
scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
"$python" -m venv "$scratch/venv"
"$scratch/venv/bin/python" -m pip install --quiet --upgrade pip
"$scratch/venv/bin/python" -m pip install --quiet -e ".[$extras]"
{
  echo "# Exact versions for scripts/setup.sh; refresh with scripts/lock.sh (see there)."
  echo "# Python $("$scratch/venv/bin/python" -c 'import platform; print(platform.python_version())'), $(uname -m), $(date -u +%Y-%m-%d)."
  "$scratch/venv/bin/python" -m pip freeze --exclude-editable | grep -v '^cloudvslam' | LC_ALL=C sort -f
} > "$out.partial"
mv "$out.partial" "$out"
echo "wrote $out ($(grep -vc '^#' "$out") packages)"
