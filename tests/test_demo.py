import subprocess
import sys

import pytest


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
    import json

    metrics = json.loads((tmp_path / "demo" / "run" / "metrics.json").read_text())["evaluation"]
    assert metrics["queries"] == 360
    assert set(metrics["pose_sources"]) == {"rgbd"}  # the default pose, as localize's
    # On the synthetic room, every frame that is processed should be localized to ~cm.
    assert metrics["translation_m"]["median"] < 0.02
    assert metrics["success_of_localized"]["5cm_5deg"] > 0.95
