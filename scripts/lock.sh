#!/usr/bin/env bash
# Refresh constraints.txt, the exact versions that scripts/setup.sh (and so .ci/run) installs:
# a fresh venv gets the newest releases that pyproject.toml allows (every extra the tests use),
# and their versions are written down. Run it on purpose, then run the tests and commit the
# file with what changed:
#
#     scripts/lock.sh && scripts/setup.sh --test && .venv/bin/python -m pytest
set -euo pipefail
cd "$(dirname "$0")/.."

python=${PYTHON:-python3}
scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
"$python" -m venv "$scratch/venv"
"$scratch/venv/bin/python" -m pip install --quiet --upgrade pip
"$scratch/venv/bin/python" -m pip install --quiet -e ".[test,bench]"
{
  echo "# Exact versions for scripts/setup.sh; refresh with scripts/lock.sh (see there)."
  echo "# Python $("$scratch/venv/bin/python" -c 'import platform; print(platform.python_version())'), $(uname -m), $(date -u +%Y-%m-%d)."
  "$scratch/venv/bin/python" -m pip freeze --exclude-editable | grep -v '^cloudvslam' | LC_ALL=C sort -f
} > constraints.txt.partial
mv constraints.txt.partial constraints.txt
echo "wrote constraints.txt ($(grep -vc '^#' constraints.txt) packages)"
