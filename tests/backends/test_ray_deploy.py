"""Getting the code onto the nodes: a node whose Python environment lacks cloudvslam searches,
because the driver ships the package through Ray's runtime environment."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
from ray_fixtures import SESSION_TOKEN, require_ray

require_ray()

from testing.ray_cluster import LoopbackCluster  # noqa: E402

from cloudvslam.assembly import task_settings_of  # noqa: E402
from cloudvslam.backends import SearchBackend  # noqa: E402
from cloudvslam.backends.inline import inline_backend  # noqa: E402
from cloudvslam.backends.ray.transport import RayTransport  # noqa: E402
from cloudvslam.config import LocalizationConfig  # noqa: E402
from cloudvslam.database import LandmarkMap  # noqa: E402
from cloudvslam.types import QueryFeatures, SearchTask  # noqa: E402


@pytest.fixture(scope="module")
def bare_environment(tmp_path_factory) -> Path:
    """A virtual environment with Ray, numpy, OpenCV and SciPy but without cloudvslam: it sees
    this environment's site-packages as a plain folder, so the editable install's path file
    there is not processed."""
    folder = tmp_path_factory.mktemp("bare") / "venv"
    subprocess.run(
        [sys._base_executable, "-m", "venv", "--without-pip", str(folder)], check=True, timeout=120
    )
    purelib = subprocess.run(
        [
            str(folder / "bin" / "python"),
            "-c",
            "import sysconfig; print(sysconfig.get_paths()['purelib'])",
        ],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    Path(purelib, "borrowed.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    ray = folder / "bin" / "ray"
    ray.write_text(f"#!{folder / 'bin' / 'python'}\nfrom ray.scripts.scripts import main\nmain()\n")
    ray.chmod(0o755)
    return folder


def test_the_bare_environment_lacks_cloudvslam(bare_environment):
    python = str(bare_environment / "bin" / "python")
    lacking = subprocess.run([python, "-c", "import cloudvslam"], capture_output=True, timeout=60)
    assert lacking.returncode != 0 and b"No module named 'cloudvslam'" in lacking.stderr
    subprocess.run([python, "-c", "import ray, cv2, numpy, scipy"], check=True, timeout=120)


def test_a_node_without_cloudvslam_serves_searches(bare_environment, seven_scenes_db, monkeypatch):
    monkeypatch.setenv("RAY_AUTH_TOKEN", SESSION_TOKEN)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    settings = task_settings_of(LocalizationConfig())
    landmark_map = LandmarkMap.load(seven_scenes_db)
    target = landmark_map.landmark(int(landmark_map.ids[10]))
    query = QueryFeatures(0, 0, target.camera, target.features)
    tasks = [
        SearchTask(part, tuple(int(i) for i in landmark_map.ids[part::3])) for part in range(3)
    ]
    with LoopbackCluster(token=SESSION_TOKEN) as cluster:
        cluster.start(num_cpus=1)
        cluster.add_node(
            num_cpus=1, resources={"bare": 1}, ray_executable=bare_environment / "bin" / "ray"
        )
        transport = RayTransport(
            "in-memory",
            settings,
            workers=3,
            address=cluster.address,
            landmark_map=landmark_map,
            node_resource="bare",
        )
        backend = SearchBackend(transport, networked=True)
        try:
            answer = backend.search(query, tasks)
            actors = backend.describe()["actors"]
        finally:
            backend.close()
    assert len(actors) == 1 and actors[0]["node"] == "127.0.0.3"
    code = actors[0]["code"]  # where the actor's cloudvslam package came from
    assert "runtime_resources" in code and not code.startswith(str(Path(__file__).parents[2]))
    expected = inline_backend(landmark_map, settings).search(query, tasks)
    got = {result.part: result for result in answer.results}
    for result in expected.results:
        assert [c.landmark_id for c in got[result.part].candidates] == [
            c.landmark_id for c in result.candidates
        ]
        assert [c.inliers for c in got[result.part].candidates] == [
            c.inliers for c in result.candidates
        ]
    best = min((c for r in answer.results for c in r.candidates), key=lambda c: c.rank_key())
    assert best.landmark_id == target.id and best.inliers > 100
