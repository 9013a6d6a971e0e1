"""Ctrl-C while gtsam is being imported (its first import takes a while, in the middle of a
``--poses slam`` build) ends the run as any Ctrl-C does: one line, exit 130, no traceback.

gtsam's extension module turns a ``KeyboardInterrupt`` raised while it initializes into
``ImportError("initialization failed")`` raised from it (measured: a SIGINT 50 to 500 ms
into ``import gtsam`` gives exactly that). The tests put a ``gtsam`` package first on the
path whose import does the same deterministically: it sends SIGINT to its own process and
lets the interrupt come out as the extension's ``ImportError``. It fakes the import, not
anything gtsam computes.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

CLI = [sys.executable, "-m", "cloudvslam.cli"]
GIVE_UP_S = 120.0

# What gtsam's extension does with an interrupt during its initialization.
INTERRUPTED_IMPORT = """
import os, signal

try:
    os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C, delivered while this import runs
except KeyboardInterrupt as interrupt:
    raise ImportError("initialization failed") from interrupt
raise AssertionError("SIGINT did not interrupt the import")
"""


def write_interrupting_gtsam(folder: Path) -> Path:
    """A folder holding a ``gtsam`` package whose import is cut short by Ctrl-C."""
    (folder / "gtsam").mkdir(parents=True)
    (folder / "gtsam" / "__init__.py").write_text(INTERRUPTED_IMPORT)
    return folder


@pytest.fixture(scope="module")
def scene(tiny_room) -> Path:
    """A few frames of a synthetic room with depth (enough for a slam map's pose graph)."""
    return tiny_room


def _ctrl_c_as_at_a_terminal() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # not the ignored SIGINT a test may leave


def test_ctrl_c_in_the_gtsam_import_of_a_slam_build_is_one_line_and_130(scene, tmp_path):
    shim = write_interrupting_gtsam(tmp_path / "path")
    out = tmp_path / "map.db"
    inherited = [os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []
    environment = {**os.environ, "PYTHONPATH": os.pathsep.join([str(shim), *inherited])}
    completed = subprocess.run(
        [*CLI, "build-db", str(scene), "--out", str(out), "--poses", "slam"],
        capture_output=True,
        text=True,
        env=environment,
        stdin=subprocess.DEVNULL,
        preexec_fn=_ctrl_c_as_at_a_terminal,
        timeout=GIVE_UP_S,
    )
    text = completed.stdout + completed.stderr
    assert completed.returncode == 130, text
    assert "Traceback" not in text and "ImportError" not in text, text
    assert "initialization failed" not in text, text
    lines = [line.strip() for line in completed.stderr.splitlines() if line.strip()]
    assert lines[-1] == "interrupted", text
    assert sum("interrupt" in line for line in lines) == 1, text
    assert not out.exists() and sorted(entry.name for entry in tmp_path.iterdir()) == ["path"]


def test_the_pose_graph_raises_the_interrupt_not_an_import_error(tmp_path, monkeypatch):
    """The library itself (no command line behind it) stops with the interrupt."""
    from cloudvslam.mapping.pose_graph import optimize_pose_graph
    from cloudvslam.mapping.settings import PoseGraphSettings

    (tmp_path / "gtsam").mkdir()
    (tmp_path / "gtsam" / "__init__.py").write_text(
        "raise ImportError('initialization failed') from KeyboardInterrupt()\n"
    )  # the extension's answer to Ctrl-C, without signalling the test process
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "gtsam", raising=False)
    with pytest.raises(KeyboardInterrupt) as raised:
        optimize_pose_graph([], [], PoseGraphSettings())
    assert type(raised.value) is KeyboardInterrupt
