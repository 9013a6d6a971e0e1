import json
import os
import subprocess
import sys

import pytest

from cloudvslam.cli.run import PROCESS_MIN_CORES


@pytest.mark.slow
def test_the_demo_runs_end_to_end(tmp_path):
    completed = subprocess.run(
        [sys.executable, "-m", "cloudvslam.cli", "demo", "--out", str(tmp_path / "demo")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert completed.returncode == 0, completed.stderr
    assert "within 10cm, 10deg (of queries)" in completed.stdout
    assert (tmp_path / "demo" / "run" / "trajectory.png").is_file()
    assert (tmp_path / "demo" / "map.db").is_file()
    # The backend "auto" chose by the cores this process may use, and the run says which.
    cores = len(os.sched_getaffinity(0))
    chosen = "process" if cores >= PROCESS_MIN_CORES else "inline"
    config = json.loads((tmp_path / "demo" / "run" / "config.json").read_text())
    assert (config["backend"]["name"], config["backend"]["workers"]) == (chosen, cores)
    metrics = json.loads((tmp_path / "demo" / "run" / "metrics.json").read_text())["evaluation"]
    assert metrics["queries"] == 360
    assert set(metrics["pose_sources"]) == {"rgbd"}  # the default pose, as localize's
    # On the synthetic room, every frame that is processed should be localized to ~cm.
    assert metrics["translation_m"]["median"] < 0.02
    assert metrics["success_of_localized"]["5cm_5deg"] > 0.95
