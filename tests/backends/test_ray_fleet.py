"""A fleet on one two-node Ray cluster: three robots (one with a smaller camera) at once, each
answered as it is when it runs alone; and two drivers against the same cluster."""

from __future__ import annotations

import os
import subprocess
import sys
from collections import Counter

import pytest
from ray_fixtures import SESSION_TOKEN, ray_cluster, require_ray

require_ray()

from cloudvslam.config import LocalizationConfig, make_settings  # noqa: E402
from cloudvslam.datasets import FrameSelection, open_dataset  # noqa: E402
from cloudvslam.datasets.tum import read_trajectory  # noqa: E402
from cloudvslam.errors import ConfigError  # noqa: E402
from cloudvslam.fleet import RobotSpec, read_robots, run_fleet  # noqa: E402
from cloudvslam.types import Status  # noqa: E402

__all__ = ["ray_cluster"]


def robots(seven_scenes) -> list[RobotSpec]:
    return [
        RobotSpec(name="first", dataset=seven_scenes, frames="700:900:8", realtime=False),
        RobotSpec(
            name="small-camera", dataset=seven_scenes, frames="500:700:8", scale=0.5, realtime=False
        ),
        RobotSpec(name="third", dataset=seven_scenes, frames="900:1000:4", realtime=False),
    ]


def test_three_robots_at_once_are_answered_as_each_alone(
    ray_cluster, seven_scenes, seven_scenes_db, tmp_path
):
    specs = robots(seven_scenes)
    ray_config = make_settings(
        LocalizationConfig,
        {"backend": {"name": "ray", "workers": 9, "address": ray_cluster.address}},
    )
    fleet = run_fleet(specs, seven_scenes_db, ray_config, tmp_path / "fleet")
    inline = make_settings(LocalizationConfig, {})
    for spec, run in zip(specs, fleet, strict=True):
        alone = run_fleet([spec], seven_scenes_db, inline, tmp_path / f"alone-{spec.name}")[0]
        together = (tmp_path / "fleet" / spec.name / "trajectory.txt").read_bytes()
        assert (
            together
            == (tmp_path / f"alone-{spec.name}" / spec.name / "trajectory.txt").read_bytes()
        )
        assert run.evaluation.success_of_queries == alone.evaluation.success_of_queries
        print(spec.name, run.evaluation.localized, "of", run.evaluation.queries, "localized")
        assert run.evaluation.localized >= 0.5 * run.evaluation.queries, spec.name
    # The smaller camera really was smaller, and still localized.
    assert fleet[1].record.results[0].num_features < fleet[0].record.results[0].num_features


def test_a_realtime_fleet_reports_each_robots_drops(
    ray_cluster, seven_scenes, seven_scenes_db, tmp_path
):
    specs = [
        RobotSpec(name="a", dataset=seven_scenes, frames="500:560", rate=1.0),
        RobotSpec(name="b", dataset=seven_scenes, frames="600:660", rate=1.0, scale=0.5),
    ]
    config = make_settings(
        LocalizationConfig,
        {"backend": {"name": "ray", "workers": 4, "address": ray_cluster.address}},
    )
    runs = run_fleet(specs, seven_scenes_db, config, tmp_path / "fleet")
    dataset = open_dataset(seven_scenes)
    for spec, run in zip(specs, runs, strict=True):
        # Each robot's results are the frames its player offered it, each once and in order,
        # none of the other robot's (counted here from its frame range, not by the fleet).
        offered = list(FrameSelection.parse(spec.frames).indices(len(dataset)))
        results = run.record.results
        assert [result.frame_index for result in results] == offered, spec.name
        assert [result.timestamp_ns for result in results] == [
            dataset.timestamp_ns(index) for index in offered
        ]
        statuses = Counter(result.status.value for result in results)
        assert run.evaluation.statuses == dict(statuses)
        assert run.evaluation.queries == len(offered)
        assert run.evaluation.dropped == statuses.get("dropped", 0)
        # A dropped frame was never searched and has no pose.
        for result in results:
            if result.status is Status.DROPPED:
                assert result.rounds == 0 and result.world_from_cam is None, spec.name
        # Its trajectory file holds exactly its localized frames.
        stamps, _ = read_trajectory(tmp_path / "fleet" / spec.name / "trajectory.txt")
        assert list(stamps) == [result.timestamp_ns for result in results if result.localized]
        # How many are served in time at 30 Hz depends on the machine's load (bench_offload
        # measures it); the first frame finds the backend idle, so it is never dropped.
        assert results[0].status is not Status.DROPPED, spec.name


def test_two_drivers_share_one_cluster(ray_cluster, seven_scenes, seven_scenes_db, tmp_path):
    """Two `cloudvslam localize --backend ray --address` processes at once against one
    cluster: both get the trajectory each gets alone."""
    ranges = ["500:600:10", "800:900:10"]

    def command(position: int, name: str) -> list[str]:
        return [
            sys.executable,
            "-m",
            "cloudvslam.cli",
            "localize",
            str(seven_scenes),
            "--db",
            str(seven_scenes_db),
            "--out",
            str(tmp_path / f"{name}{position}"),
            "--frames",
            ranges[position],
            "--backend",
            "ray",
            "--workers",
            "3",
            "--address",
            ray_cluster.address,
        ]

    environment = dict(os.environ, RAY_AUTH_TOKEN=SESSION_TOKEN)
    for position in range(2):
        subprocess.run(command(position, "alone"), env=environment, check=True, timeout=600)
    both = [subprocess.Popen(command(position, "both"), env=environment) for position in range(2)]
    assert [process.wait(timeout=600) for process in both] == [0, 0]
    for position in range(2):
        assert (tmp_path / f"both{position}" / "trajectory.txt").read_bytes() == (
            tmp_path / f"alone{position}" / "trajectory.txt"
        ).read_bytes()


def test_robots_files_are_checked(tmp_path):
    path = tmp_path / "robots.toml"
    path.write_text('[[robot]]\nname = "a"\ndataset = "x"\nspeed = 2\n')
    with pytest.raises(ConfigError, match=r"robot 1: speed: Extra inputs"):
        read_robots(path)
    path.write_text('[[robot]]\nname = "a"\ndataset = "x"\n[[robot]]\nname = "a"\ndataset = "y"\n')
    with pytest.raises(ConfigError, match="names must differ"):
        read_robots(path)
    path.write_text('[[robot]]\nname = "a"\ndataset = "data"\n')
    assert read_robots(path)[0].dataset == tmp_path / "data"
