"""The Ray backend on a real two-node loopback cluster: the same answers as inline, a worker
killed mid-run, a whole node lost, deadlines, cloud-side extraction and `cluster status`.

The 7-Scenes split of the core issue: database from frames 0:500 at 2 Hz, queries 500:1000.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from ray_fixtures import SESSION_TOKEN, listening_processes, ray_cluster, require_ray

require_ray()

import ray  # noqa: E402

from cloudvslam.assembly import task_settings_of  # noqa: E402
from cloudvslam.backends import SearchBackend, make_backend  # noqa: E402
from cloudvslam.backends.inline import inline_backend  # noqa: E402
from cloudvslam.backends.ray import private_network  # noqa: E402
from cloudvslam.backends.ray.runtime import NAMESPACE, check_reachable  # noqa: E402
from cloudvslam.backends.ray.transport import RayTransport  # noqa: E402
from cloudvslam.config import BackendSettings, LocalizationConfig, make_settings  # noqa: E402
from cloudvslam.database import LandmarkDatabase, LandmarkMap  # noqa: E402
from cloudvslam.datasets import FrameSelection, open_dataset  # noqa: E402
from cloudvslam.errors import BackendError, ConfigError  # noqa: E402
from cloudvslam.evaluation import evaluate  # noqa: E402
from cloudvslam.features import FeatureExtractor  # noqa: E402
from cloudvslam.localization import Localizer  # noqa: E402
from cloudvslam.pipeline import ground_truth_of, localize_dataset  # noqa: E402
from cloudvslam.results import localized_trajectory  # noqa: E402
from cloudvslam.retrieval.retriever import Retriever  # noqa: E402
from cloudvslam.types import Status  # noqa: E402

__all__ = ["ray_cluster"]  # the fixture, imported for pytest

QUERIES = FrameSelection(500, 1000)
EVERY_SECOND = FrameSelection(500, 1000, 2)
EVERY_TENTH = FrameSelection(500, 1000, 10)
FAULT_DEADLINE_S = 0.5  # generous for a loaded 2-core machine; a dead worker still misses it


def run_frames(
    backend, database, dataset, selection, deadline_s=None, between_frames=None, extractor=None
):
    """Localize the selected frames with ``backend``, as ``localize_dataset`` does."""
    config = LocalizationConfig()
    landmark_map = LandmarkMap.load(database)
    with LandmarkDatabase(database) as store:
        extractor = extractor or FeatureExtractor.from_settings(store.feature_settings)
        retriever = Retriever.from_database(store)
    localizer = Localizer.from_config(landmark_map, backend, extractor, config, retriever)
    results = []
    for position, index in enumerate(selection.indices(len(dataset))):
        if between_frames:
            between_frames(position)
        frame = dataset.load_frame(index, with_depth=False)
        results.append(localizer.localize(frame, deadline_s))
    return results


def ray_backend(cluster, database, workers=9, **options) -> SearchBackend:
    config = LocalizationConfig()
    transport = RayTransport(
        database,
        task_settings_of(config),
        workers=workers,
        address=cluster.address,
        landmark_map=LandmarkMap.load(database),
        **options,
    )
    return SearchBackend(transport, networked=True)


def inline_results(database, dataset, selection):
    backend = inline_backend(LandmarkMap.load(database), task_settings_of(LocalizationConfig()))
    return run_frames(backend, database, dataset, selection)


def assert_same_results(expected, actual):
    assert len(expected) == len(actual)
    for a, b in zip(expected, actual, strict=True):
        assert (a.frame_index, a.status, a.stage, a.rounds, a.best_landmark_id) == (
            b.frame_index,
            b.status,
            b.stage,
            b.rounds,
            b.best_landmark_id,
        ), f"frame {a.frame_index}"
        assert (a.inliers, a.matches, a.landmarks_searched) == (
            b.inliers,
            b.matches,
            b.landmarks_searched,
        ), f"frame {a.frame_index}"
        assert not b.partial and b.retries == 0
        if a.world_from_cam is None:
            assert b.world_from_cam is None
        else:
            assert np.allclose(a.world_from_cam, b.world_from_cam, atol=1e-9), a.frame_index


def assert_accuracy_kept(fault, results, fault_free_results, dataset) -> None:
    """Within 2 points of the fault-free share within 10 cm and 10 deg (printed for the log)."""
    fault_free = success_share(fault_free_results, dataset, EVERY_SECOND)
    faulty = success_share(results, dataset, EVERY_SECOND)
    retries = sum(result.retries for result in results)
    partial = sum(result.partial for result in results)
    print(
        f"{fault}: {faulty:.1%} within 10 cm, 10 deg against {fault_free:.1%} fault-free; "
        f"{retries} retries, {partial} partial frames of {len(results)}"
    )
    assert abs(faulty - fault_free) <= 0.02


def success_share(results, dataset, selection) -> float:
    truth_ns, truth_poses = ground_truth_of(dataset, selection)
    stamps, poses = localized_trajectory(results)
    return evaluate(stamps, poses, truth_ns, truth_poses, results).success_of_queries["10cm_10deg"]


def nodes_used(results) -> set[str]:
    return {entry.split("@")[1] for result in results for entry in result.workers.split()}


@pytest.fixture(scope="module")
def dataset(seven_scenes):
    return open_dataset(seven_scenes)


@pytest.fixture(scope="module")
def inline_every_second(seven_scenes_db, dataset):
    return inline_results(seven_scenes_db, dataset, EVERY_SECOND)


# ---- same answers ---------------------------------------------------------------------------


def test_workers_spread_over_the_nodes_and_answer_as_inline(ray_cluster, seven_scenes_db, dataset):
    expected = inline_results(seven_scenes_db, dataset, EVERY_TENTH)
    settings = BackendSettings(name="ray", workers=9, address=ray_cluster.address)
    backend = make_backend(settings, seven_scenes_db, task_settings_of(LocalizationConfig()), None)
    try:
        results = run_frames(backend, seven_scenes_db, dataset, EVERY_TENTH)
        description = backend.describe()
    finally:
        backend.close()
    assert_same_results(expected, results)
    workers = description["workers"]
    assert len(workers) == 9 and all(worker["alive"] for worker in workers)
    assert {worker["node"] for worker in workers} == {"127.0.0.2", "127.0.0.3"}
    assert sorted(collections_count(worker["node"] for worker in workers)) == [4, 5]
    assert all(worker["landmarks"] == 34 for worker in workers)
    actors = description["actors"]  # one per node, holding the map once in its object store
    assert len(actors) == 2 and all(actor["shared_map"] for actor in actors)
    assert sorted(len(actor["slots"]) for actor in actors) == [4, 5]
    assert nodes_used(results) == {"127.0.0.2", "127.0.0.3"}  # the per-frame log says where
    assert description["wire"]["frames"] == len(results)
    assert 40_000 < description["wire"]["query_features_bytes_per_frame"] < 120_000
    assert not ray.is_initialized()  # close() disconnects; the cluster stays up


def collections_count(values) -> list[int]:
    counts: dict = {}
    for value in values:
        counts[value] = counts.get(value, 0) + 1
    return list(counts.values())


@pytest.mark.slow
def test_the_whole_split_equals_inline_through_localize_dataset(
    ray_cluster, seven_scenes, seven_scenes_db, seven_scenes_inline_run, tmp_path
):
    # Offline runs have no deadline and warm every worker first: the cluster gives the very
    # same trajectory file as inline, byte for byte (the process backend's is checked so in
    # test_seven_scenes_acceptance.py).
    inline = seven_scenes_inline_run
    config = make_settings(
        LocalizationConfig,
        {"backend": {"name": "ray", "workers": 9, "address": ray_cluster.address}},
    )
    clustered = localize_dataset(seven_scenes, seven_scenes_db, tmp_path / "ray", config, QUERIES)
    assert len(clustered.record.results) == 500
    assert_same_results(inline.record.results, clustered.record.results)
    trajectory = (inline.out / "trajectory.txt").read_bytes()
    assert (tmp_path / "ray" / "trajectory.txt").read_bytes() == trajectory
    assert clustered.evaluation.success_of_queries == inline.evaluation.success_of_queries
    saved = json.loads((tmp_path / "ray" / "config.json").read_text())
    assert saved["backend"]["name"] == "ray" and saved["backend"]["deadline_ms"] is None
    assert saved["run"]["backend"]["backend"] == "ray"
    assert len(saved["run"]["backend"]["workers"]) == 9


def test_path_mode_reads_the_database_on_each_node(ray_cluster, seven_scenes_db, dataset):
    selection = FrameSelection(500, 1000, 50)
    expected = inline_results(seven_scenes_db, dataset, selection)
    backend = ray_backend(ray_cluster, seven_scenes_db, workers=4, map_mode="path")
    try:
        results = run_frames(backend, seven_scenes_db, dataset, selection)
        actors = backend.describe()["actors"]
    finally:
        backend.close()
    assert_same_results(expected, results)
    for actor in actors:
        assert actor["map_source"] == f"path {seven_scenes_db} (read on {actor['node']})"
        assert actor["shared_map"]  # an object of the node's store, not a private copy


# ---- rounds and deadlines -------------------------------------------------------------------


def test_a_missed_deadline_is_partial_and_its_answers_never_reach_a_later_round(
    ray_cluster, seven_scenes_db, dataset
):
    landmark_map = LandmarkMap.load(seven_scenes_db)
    settings = task_settings_of(LocalizationConfig())
    inline = inline_backend(landmark_map, settings)
    with LandmarkDatabase(seven_scenes_db) as store:
        extractor = FeatureExtractor.from_settings(store.feature_settings)
    frame = dataset.load_frame(600, with_depth=False)
    from cloudvslam.types import QueryFeatures, SearchTask

    query = QueryFeatures(600, frame.timestamp_ns, frame.camera, extractor.extract(frame.color_bgr))
    ids = [int(i) for i in landmark_map.ids]
    first = [SearchTask(part, tuple(ids[part::9])) for part in range(9)]
    second = [SearchTask(part, tuple(ids[(part + 4) % 9 :: 9])) for part in range(9)]
    backend = ray_backend(ray_cluster, seven_scenes_db, workers=3)
    try:
        late = backend.search(query, first, deadline_s=1e-4)
        assert late.partial and late.missing_parts and len(late.results) < 9
        answered = backend.search(query, second)  # no deadline: waits for every part
        repeated = backend.search(query, second, deadline_s=30.0)
        puts = backend.describe()["wire"]["frames"]
    finally:
        backend.close()
    assert puts == 1  # the wire statistics count the query once for its three rounds
    reference = {result.part: result for result in inline.search(query, second).results}
    for round_ in (answered, repeated):
        assert not round_.partial and len(round_.results) == 9
        for result in round_.results:
            expected = reference[result.part]
            assert [c.landmark_id for c in result.candidates] == [
                c.landmark_id for c in expected.candidates
            ]
            assert [c.inliers for c in result.candidates] == [
                c.inliers for c in expected.candidates
            ]


# ---- failures -------------------------------------------------------------------------------


def test_a_killed_node_actor_is_replaced_and_no_frame_is_lost(
    ray_cluster, seven_scenes_db, dataset, inline_every_second
):
    backend = ray_backend(ray_cluster, seven_scenes_db, workers=9)
    placed = {worker["worker"]: worker["node"] for worker in backend.describe()["workers"]}
    victim = next(
        actor["name"] for actor in backend.describe()["actors"] if actor["node"] == "127.0.0.3"
    )

    def kill_during_the_next_frame(position):
        if position == 40:
            actor = ray.get_actor(victim, namespace=NAMESPACE)
            threading.Timer(0.01, ray.kill, [actor], {"no_restart": True}).start()

    try:
        results = run_frames(
            backend,
            seven_scenes_db,
            dataset,
            EVERY_SECOND,
            FAULT_DEADLINE_S,
            kill_during_the_next_frame,
        )
        description = backend.describe()
    finally:
        backend.close()
    assert len(results) == len(inline_every_second) == 250
    assert all(result.status in (Status.OK, Status.LOST) for result in results)
    assert sum(result.retries for result in results) >= 1  # its parts went to another worker
    moved = {label for label, node in placed.items() if node == "127.0.0.3"}
    assert len(moved) == 4
    # The node that lost its actor is suspect for a while: its workers joined the other actor.
    for worker in description["workers"]:
        assert worker["alive"], worker
        if worker["worker"] in moved:
            assert worker["node"] == "127.0.0.2"
    assert description["replacements"] == 1
    assert victim not in {actor["name"] for actor in description["actors"]}
    assert_accuracy_kept("killed actor", results, inline_every_second, dataset)


def test_cluster_status_shows_nodes_workers_and_latency(ray_cluster, seven_scenes_db, dataset):
    backend = ray_backend(ray_cluster, seven_scenes_db, workers=4)
    try:
        run_frames(backend, seven_scenes_db, dataset, FrameSelection(500, 560, 6))
        environment = dict(os.environ, RAY_AUTH_TOKEN=SESSION_TOKEN, COLUMNS="200")
        command = [sys.executable, "-c", "from cloudvslam.backends.ray.cli import app; app()"]
        as_json = subprocess.run(
            [*command, "status", "--address", ray_cluster.address, "--json"],
            capture_output=True,
            text=True,
            env=environment,
            timeout=120,
            check=True,
        )
        table = subprocess.run(
            [*command, "status", "--address", ray_cluster.address],
            capture_output=True,
            text=True,
            env=environment,
            timeout=120,
            check=True,
        )
    finally:
        backend.close()
    status = json.loads(as_json.stdout)
    assert sorted(node["ip"] for node in status["nodes"] if node["alive"]) == [
        "127.0.0.2",
        "127.0.0.3",
    ]
    mine = [worker for worker in status["workers"] if worker["run"] == backend.transport.run_id]
    assert len(mine) == 2 and all(worker["answered"] for worker in mine)  # an actor per node
    assert {worker["node_ip"] for worker in mine} == {"127.0.0.2", "127.0.0.3"}
    # 4 workers over 2 nodes of 1 CPU each: one thread per node (no more threads than cores).
    assert sorted(worker["threads"] for worker in mine) == [1, 1]
    for worker in mine:
        assert worker["landmarks"] == 34 and worker["kernel"]
        assert worker["tasks_served"] > 0 and worker["task_ms"]["p95"] >= worker["task_ms"]["p50"]
        assert worker["memory"]["rss"] > 0
    assert "127.0.0.2" in table.stdout and "127.0.0.3" in table.stdout


def test_a_master_on_the_cluster_extracts_and_png_gives_the_robot_results(
    ray_cluster, seven_scenes, seven_scenes_db, tmp_path
):
    """``--extract-on cloud``: the robot sends images to a master actor on the cluster, which
    extracts ORB, searches on its workers and answers with the pose."""
    selection = FrameSelection(500, 1000, 50)

    def localize(name: str, backend: dict):
        config = make_settings(LocalizationConfig, {"backend": backend})
        return localize_dataset(seven_scenes, seven_scenes_db, tmp_path / name, config, selection)

    cluster = {"name": "ray", "workers": 3, "address": ray_cluster.address}
    localize("here", {"name": "inline"})
    png = localize("png", {**cluster, "extract_on": "cloud", "image_codec": "png"})
    jpeg = localize("jpeg", {**cluster, "extract_on": "cloud", "image_codec": "jpeg"})
    # Lossless images: the very same features in the cloud, so the very same trajectory.
    assert (tmp_path / "png" / "trajectory.txt").read_bytes() == (
        tmp_path / "here" / "trajectory.txt"
    ).read_bytes()
    assert jpeg.evaluation.localized >= 0.8 * len(jpeg.record.results)
    sent = {
        name: run.config["run"]["backend"]["bytes_up"] / len(run.record.results)
        for name, run in (("png", png), ("jpeg", jpeg))
    }
    # Each image goes with its registered depth (the RGB-D pose), lossless: at most raw sizes.
    assert 20_000 < sent["jpeg"] < sent["png"] < 640 * 480 * (3 + 4)
    master = jpeg.config["run"]["backend"]["master"]
    assert master["backend"] == "ray" and master["landmarks"] == 34
    assert len(master["search"]["workers"]) == 3
    assert not ray.is_initialized()


def test_connection_problems_are_clear_errors(ray_cluster):
    from testing.processes import free_port

    config = LocalizationConfig()
    with pytest.raises(BackendError, match=r"cannot connect to the Ray cluster at 127\.0\.0\.2"):
        RayTransport("unused.db", task_settings_of(config), 9, address=f"127.0.0.2:{free_port()}")
    with pytest.raises(ConfigError, match="not a Ray address"):
        RayTransport("unused.db", task_settings_of(config), 9, address="no-port-here")
    with pytest.raises(
        BackendError, match=r"search actor on .* failed to start: .*no such database file"
    ):
        RayTransport(
            "/nowhere/map.db", task_settings_of(config), 2, ray_cluster.address, map_mode="path"
        )
    with pytest.raises(ConfigError, match="map mode"):
        RayTransport("unused.db", task_settings_of(config), 9, map_mode="carrier-pigeon")
    assert not ray.is_initialized()


def _reachable_from(namespace: int, address: str) -> BackendError | None:
    """``check_reachable(address)`` from a thread in ``namespace``: None, or what it raised."""
    outcome: list[BackendError | None] = [None]

    def probe() -> None:
        joined = private_network.join(namespace)
        assert joined is not None
        try:
            check_reachable(address)
        except BackendError as error:
            outcome[0] = error
        finally:
            joined.leave()

    thread = threading.Thread(target=probe)
    thread.start()
    thread.join()
    return outcome[0]


def test_the_loopback_cluster_listens_on_nothing_outside(ray_cluster):
    """Ray binds every interface, so the test cluster runs in a network namespace of its own:
    none of its processes listens in the machine's, nobody there reaches its head, and this
    thread (which joined the cluster's namespace) does."""
    if os.geteuid() != 0:
        pytest.skip("a network namespace of the clusters' own needs root")
    processes = ray_cluster.leftover_processes()
    assert {"gcs_server", "raylet"} <= {name for _, name in processes}
    assert listening_processes({pid for pid, _ in processes}) == {}
    check_reachable(ray_cluster.address)
    assert ray_cluster.machine_network is not None
    refused = _reachable_from(ray_cluster.machine_network, ray_cluster.address)
    assert isinstance(refused, BackendError) and "cannot connect" in str(refused)
    for node in ray_cluster.nodes:
        assert "usage stats collection is enabled" not in node.log.read_text().lower()


def test_without_an_address_a_local_ray_is_started_and_stopped(monkeypatch):
    from cloudvslam.types import Camera, Features, Landmark, QueryFeatures, SearchTask

    monkeypatch.setenv("RAY_AUTH_TOKEN", SESSION_TOKEN)  # else Ray writes ~/.ray/auth_token
    camera = Camera(640, 480, 525.0, 525.0, 319.5, 239.5)
    rng = np.random.default_rng(0)
    landmarks = [
        Landmark(
            index,
            index,
            np.eye(4),
            camera,
            Features(
                rng.uniform(0, 600, (300, 2)).astype(np.float32),
                rng.integers(0, 256, (300, 32), dtype=np.uint8),
            ),
        )
        for index in range(12)
    ]
    landmark_map = LandmarkMap.from_landmarks(landmarks)
    target = landmark_map.landmark(5)
    query = QueryFeatures(
        0,
        0,
        camera,
        Features(target.features.keypoints_uv.copy(), target.features.descriptors.copy()),
    )
    tasks = [SearchTask(part, tuple(range(part * 4, part * 4 + 4))) for part in range(3)]
    settings = task_settings_of(LocalizationConfig())
    transport = RayTransport("in-memory", settings, workers=2, landmark_map=landmark_map)
    backend = SearchBackend(transport, networked=True)
    try:
        assert ray.is_initialized() and len(ray.nodes()) == 1
        answer = backend.search(query, tasks)
    finally:
        backend.close()
    assert not ray.is_initialized()  # the local Ray stopped with the backend
    expected = inline_backend(landmark_map, settings).search(query, tasks)
    by_part = {result.part: result for result in answer.results}
    for result in expected.results:
        assert [c.landmark_id for c in by_part[result.part].candidates] == [
            c.landmark_id for c in result.candidates
        ]
    assert by_part[1].candidates[0].landmark_id == 5


# The lost node runs last: the cluster keeps a dead node afterwards.
def test_a_lost_node_is_survived_and_its_workers_move(
    ray_cluster, seven_scenes_db, dataset, inline_every_second
):
    victim = ray_cluster.add_node(num_cpus=1, resources={"victim": 1})
    backend = ray_backend(ray_cluster, seven_scenes_db, workers=9, unresponsive_s=10.0)
    killer = threading.Timer(0.01, ray_cluster.kill_node, [victim])

    def kill_the_node(position):
        if position == 60:
            killer.start()  # during frame 60's rounds
        if position == 61:  # frame 61 starts once the node's raylet is gone
            killer.join()
            while victim.raylet_pid() is not None:
                time.sleep(0.01)

    try:
        placed = {worker["worker"]: worker["node"] for worker in backend.describe()["workers"]}
        assert sorted(set(placed.values())) == ["127.0.0.2", "127.0.0.3", victim.ip]
        results = run_frames(
            backend, seven_scenes_db, dataset, EVERY_SECOND, FAULT_DEADLINE_S, kill_the_node
        )
        description = backend.describe()
    finally:
        backend.close()
    assert not victim.alive() and victim.raylet_pid() is None
    assert len(results) == 250
    assert all(result.status in (Status.OK, Status.LOST) for result in results)
    assert sum(result.retries for result in results) + sum(r.partial for r in results) >= 1
    lost = {label for label, node in placed.items() if node == victim.ip}
    assert len(lost) == 3
    for worker in description["workers"]:
        if worker["worker"] in lost:
            assert worker["node"] != victim.ip
        assert worker["alive"], worker
    assert description["replacements"] >= 1
    # The node's actor processes outlive their raylet until they notice (a second or more);
    # they end themselves at their next call instead, so nothing sent after the raylet's
    # death runs there, however fast the frames.
    assert victim.ip in nodes_used(results[:60])
    assert victim.ip not in nodes_used(results[61:])
    assert_accuracy_kept("killed node", results, inline_every_second, dataset)


def test_two_nodes_on_one_address_each_get_an_actor(seven_scenes_db, dataset, monkeypatch):
    """Two `ray start` on one machine with one --node-ip-address: actor names used to clash
    (ActorAlreadyExistsError); they are named by node id."""
    from testing.ray_cluster import LoopbackCluster

    if ray.is_initialized():  # attached to the module's cluster by an earlier test
        ray.shutdown()
    monkeypatch.setenv("RAY_AUTH_TOKEN", SESSION_TOKEN)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    with LoopbackCluster(token=SESSION_TOKEN) as cluster:
        cluster.start(num_cpus=1)
        twin = cluster.add_node(num_cpus=1, ip=cluster.nodes[0].ip)
        assert twin.ip == cluster.nodes[0].ip
        backend = ray_backend(cluster, seven_scenes_db, workers=4)
        try:
            description = backend.describe()
            results = run_frames(backend, seven_scenes_db, dataset, FrameSelection(500, 520, 4))
        finally:
            backend.close()
    actors = description["actors"]
    assert len(actors) == 2 and len({actor["name"] for actor in actors}) == 2
    assert {actor["node"] for actor in actors} == {twin.ip}
    assert all(result.status is Status.OK for result in results)
