"""Every script in scripts/ answers --help with its usage and does nothing else: a user reads
what a setup script does before running it (``scripts/setup_ros.sh --help`` used to install
ROS 1, and ``scripts/setup.sh --help`` called --help an unknown option)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(
    path.name for path in (ROOT / "scripts").iterdir() if path.suffix in (".py", ".sh")
)


def test_the_scripts_are_found():
    assert {"setup.sh", "setup_ros.sh", "viewer_screenshot.py", "check_architecture.py"} <= set(
        SCRIPTS
    )


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_script_answers_help(script):
    path = ROOT / "scripts" / script
    runner = [sys.executable] if path.suffix == ".py" else ["bash"]
    done = subprocess.run(
        [*runner, str(path), "--help"], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    output = done.stdout + done.stderr
    assert done.returncode == 0, output[-2000:]
    assert "usage" in output.lower(), output[-2000:]
    # A few lines of text, not the output of a setup that ran.
    assert len(output.splitlines()) < 60
