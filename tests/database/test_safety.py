"""No map is lost: exclusive publishing, killed writers, SIGTERM, odd file names, permissions."""

from __future__ import annotations

import os
import signal
import sqlite3
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cloudvslam.config import FeatureSettings, KeyframeSettings
from cloudvslam.database import DatabaseWriter, LandmarkDatabase, LandmarkMap
from cloudvslam.database import files as files_module
from cloudvslam.errors import DatabaseError
from cloudvslam.types import Camera, Features, Landmark

CAMERA = Camera(64, 48, 50.0, 50.0, 31.5, 23.5)

# A writer in another process: adds COUNT landmarks of 2000 keypoints (enough to spill
# SQLite's page cache into the file, so that killing it leaves a hot journal), writes the
# marker file, then waits inside the transaction to be killed.
WRITER_SCRIPT = """
import faulthandler, signal, sys, time
import numpy as np
from cloudvslam.config import FeatureSettings, KeyframeSettings
from cloudvslam.database import DatabaseAppender, DatabaseWriter
from cloudvslam.types import Camera, Features, Landmark

kind, path, marker, count = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
faulthandler.register(signal.SIGUSR1, all_threads=True)  # where it is, if it never ends
rng = np.random.default_rng(1)
camera = Camera(64, 48, 50.0, 50.0, 31.5, 23.5)

def landmark(landmark_id):
    features = Features(
        rng.uniform(0, 60, (2000, 2)).astype(np.float32),
        rng.integers(0, 256, (2000, 32), dtype=np.uint8),
    )
    return Landmark(landmark_id, landmark_id, np.eye(4), camera, features, None)

if kind == "add":
    writer = DatabaseAppender(path)
else:
    writer = DatabaseWriter(path, FeatureSettings(), KeyframeSettings())
with writer:
    first = writer.next_id if kind == "add" else 0
    for i in range(count):
        writer.add(landmark(first + i))
    open(marker, "w").write("inside the transaction")
    while True:
        time.sleep(0.05)
"""


def make_landmarks(count: int, seed: int = 0) -> list[Landmark]:
    rng = np.random.default_rng(seed)
    landmarks = []
    for i in range(count):
        n = int(rng.integers(5, 40))
        landmarks.append(
            Landmark(
                i,
                i * 500_000_000,
                np.eye(4),
                CAMERA,
                Features(
                    rng.uniform(0, 60, (n, 2)).astype(np.float32),
                    rng.integers(0, 256, (n, 32), dtype=np.uint8),
                ),
                rng.normal(size=(n, 3)).astype(np.float32),
            )
        )
    return landmarks


def write(path: Path, count: int = 3, **kwargs) -> None:
    with DatabaseWriter(path, FeatureSettings(), KeyframeSettings(), **kwargs) as writer:
        for landmark in make_landmarks(count):
            writer.add(landmark)


def start_writer(tmp_path: Path, kind: str, path: Path, count: int) -> subprocess.Popen:
    """The writer script in a subprocess, returned once it is inside its transaction."""
    script = tmp_path / "writer_script.py"
    script.write_text(WRITER_SCRIPT)
    marker = tmp_path / f"marker-{time.monotonic_ns()}"
    process = subprocess.Popen(
        [sys.executable, str(script), kind, str(path), str(marker), str(count)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while not marker.exists():
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            raise AssertionError(f"writer did not start: {process.communicate()}")
        time.sleep(0.02)
    return process


def stopped_by(process: subprocess.Popen, signum: int) -> str:
    """Send ``signum`` and wait for the writer to end; its stderr. A writer still running a
    minute later fails the test with what it was doing: its kernel wait channel and every
    thread's Python stack (faulthandler, on SIGUSR1)."""
    process.send_signal(signum)
    try:
        return process.communicate(timeout=60)[1]
    except subprocess.TimeoutExpired:
        state = Path(f"/proc/{process.pid}/status").read_text().splitlines()[2]
        wchan = Path(f"/proc/{process.pid}/wchan").read_text()
        process.send_signal(signal.SIGUSR1)
        time.sleep(2)
        process.kill()
        stderr = process.communicate()[1]
        raise AssertionError(
            f"writer still running 60 s after {signal.Signals(signum).name}: {state}, "
            f"wchan {wchan}\n{stderr}"
        ) from None


def test_two_builds_racing_to_one_path_exactly_one_wins(tmp_path):
    path = tmp_path / "map.db"
    both_inside = threading.Barrier(2)
    outcomes: dict[int, str] = {}

    def build(count: int) -> None:
        try:
            with DatabaseWriter(path, FeatureSettings(), KeyframeSettings()) as writer:
                for landmark in make_landmarks(count):
                    writer.add(landmark)
                both_inside.wait(timeout=30)  # both passed the "exists?" check
            outcomes[count] = "published"
        except DatabaseError as error:
            outcomes[count] = str(error)

    threads = [threading.Thread(target=build, args=(count,)) for count in (2, 5)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    winners = [count for count, outcome in outcomes.items() if outcome == "published"]
    assert len(winners) == 1, outcomes
    loser = ({2, 5} - set(winners)).pop()
    assert str(path) in outcomes[loser] and "exists" in outcomes[loser]
    assert len(LandmarkDatabase(path)) == winners[0]  # the winner's map, not replaced
    assert sorted(entry.name for entry in tmp_path.iterdir()) == ["map.db"]


def test_overwrite_replaces_and_a_late_exclusive_build_fails(tmp_path):
    path = tmp_path / "map.db"
    writer = DatabaseWriter(path, FeatureSettings(), KeyframeSettings())
    with pytest.raises(DatabaseError, match=r"map\.db: exists"), writer:
        writer.add(make_landmarks(1)[0])
        write(path, 4)  # another build publishes while this one runs
    assert len(LandmarkDatabase(path)) == 4
    write(path, 2, overwrite=True)
    assert len(LandmarkDatabase(path)) == 2
    assert sorted(entry.name for entry in tmp_path.iterdir()) == ["map.db"]


def test_a_db_add_killed_mid_transaction_is_rolled_back_on_the_next_open(tmp_path):
    path = tmp_path / "map.db"
    write(path, 3)
    process = start_writer(tmp_path, "add", path, 120)
    process.send_signal(signal.SIGKILL)
    process.wait()
    journal = tmp_path / "map.db-journal"
    assert journal.exists() and journal.stat().st_size > 0  # a hot journal is left
    with LandmarkDatabase(path) as database:  # read-only open: rolls it back first
        assert len(database) == 3
        assert database.integrity_problems() == []
    assert not journal.exists()
    assert len(LandmarkMap.load(path)) == 3


def test_a_hot_journal_in_a_read_only_location_says_what_to_do(tmp_path, monkeypatch):
    path = tmp_path / "map.db"
    write(path, 3)
    process = start_writer(tmp_path, "add", path, 120)
    process.send_signal(signal.SIGKILL)
    process.wait()
    # Tests run as root, to whom everything is writable: pretend the folder is read-only.
    monkeypatch.setattr(files_module.os, "access", lambda *args, **kwargs: False)
    with pytest.raises(DatabaseError, match=r"map\.db-journal.*read-only.*Do not delete"):
        LandmarkDatabase(path)
    monkeypatch.undo()
    assert len(LandmarkDatabase(path)) == 3


def test_sigterm_during_db_add_rolls_back(tmp_path):
    path = tmp_path / "map.db"
    write(path, 3)
    process = start_writer(tmp_path, "add", path, 120)
    stderr = stopped_by(process, signal.SIGTERM)
    assert process.returncode != -signal.SIGTERM and "KeyboardInterrupt" in stderr
    assert not (tmp_path / "map.db-journal").exists()  # rolled back by the appender itself
    assert len(LandmarkDatabase(path)) == 3


def test_sigterm_during_a_build_leaves_no_file(tmp_path):
    path = tmp_path / "out" / "map.db"
    path.parent.mkdir()
    process = start_writer(tmp_path, "build", path, 5)
    assert any(entry.name.endswith(".partial") for entry in path.parent.iterdir())
    stderr = stopped_by(process, signal.SIGTERM)
    assert "KeyboardInterrupt" in stderr
    assert list(path.parent.iterdir()) == []


def test_the_next_build_sweeps_a_killed_builds_partial_file(tmp_path):
    path = tmp_path / "out" / "map.db"
    path.parent.mkdir()
    process = start_writer(tmp_path, "build", path, 5)
    process.send_signal(signal.SIGKILL)
    process.wait()
    left = [entry.name for entry in path.parent.iterdir()]
    assert left and all(name.startswith(".map.db.") for name in left)
    write(path, 2)
    assert [entry.name for entry in path.parent.iterdir()] == ["map.db"]


def test_only_partials_of_writers_that_are_gone_are_swept(tmp_path):
    finished = subprocess.Popen([sys.executable, "-c", "pass"])
    finished.wait()
    host = files_module.host_token()
    names = {
        "dead": f".map.db.{host}-{finished.pid}-0badc0de.partial",
        "dead journal": f".map.db.{host}-{finished.pid}-0badc0de.partial-journal",
        "running build": f".map.db.{host}-{os.getppid()}-12345678.partial",
        "this process": f".map.db.{host}-{os.getpid()}-87654321.partial",
        "other host": f".map.db.00000000-{finished.pid}-0badc0de.partial",
        "unknown origin": ".map.db.k3j4h5.partial",
        "other map": f".other.db.{host}-{finished.pid}-0badc0de.partial",
    }
    for name in names.values():
        (tmp_path / name).write_bytes(b"x")
    removed = files_module.sweep_stale_partials(tmp_path / "map.db")
    assert sorted(entry.name for entry in removed) == sorted([names["dead"], names["dead journal"]])
    kept = {entry.name for entry in tmp_path.iterdir()}
    assert kept == set(names.values()) - {names["dead"], names["dead journal"]}


@pytest.mark.parametrize("name", ["a%20b.db", "x#y.db", "q?mode=rwc.db", "50%.db", "é ü.db"])
def test_names_with_uri_characters_open_exactly_that_file(tmp_path, name):
    path = tmp_path / name
    write(path, 3)
    assert [entry.name for entry in tmp_path.iterdir()] == [name]
    with LandmarkDatabase(path) as database:
        assert len(database) == 3
    assert len(LandmarkMap.load(path)) == 3
    assert [entry.name for entry in tmp_path.iterdir()] == [name]  # nothing else created


def test_an_escaped_name_does_not_open_its_unescaped_twin(tmp_path):
    write(tmp_path / "a b.db", 3)  # what file:/.../a%20b.db would mean unescaped
    (tmp_path / "a%20b.db").write_bytes(b"not a database at all" * 10)
    with pytest.raises(DatabaseError, match=r"a%20b\.db: not a cloudvslam database"):
        LandmarkDatabase(tmp_path / "a%20b.db")
    (tmp_path / "m#x.db").write_bytes(b"not a database at all" * 10)
    write(tmp_path / "m", 2)  # what file:/.../m#x.db would mean unescaped
    with pytest.raises(DatabaseError, match=r"m#x\.db: not a cloudvslam database"):
        LandmarkDatabase(tmp_path / "m#x.db")


@pytest.mark.parametrize(("umask", "mode"), [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_maps_get_the_users_umask(tmp_path, umask, mode):
    previous = os.umask(umask)
    try:
        write(tmp_path / "map.db", 2)
        write(tmp_path / "map.db", 2, overwrite=True)
    finally:
        os.umask(previous)
    assert stat.S_IMODE((tmp_path / "map.db").stat().st_mode) == mode


def test_a_full_disk_is_a_database_error_and_leaves_nothing(tmp_path, monkeypatch):
    path = tmp_path / "map.db"
    writer = DatabaseWriter(path, FeatureSettings(), KeyframeSettings())
    with pytest.raises(DatabaseError, match=r"map\.db.*cannot write"), writer:
        writer.rows.connection.execute("PRAGMA max_page_count = 8")  # a disk that fills up
        for landmark in make_landmarks(50):
            writer.add(landmark)
    assert list(tmp_path.iterdir()) == []


def test_appender_writes_after_a_recovered_journal(tmp_path):
    from cloudvslam.database import DatabaseAppender

    path = tmp_path / "map.db"
    write(path, 3)
    process = start_writer(tmp_path, "add", path, 120)
    process.send_signal(signal.SIGKILL)
    process.wait()
    appender = DatabaseAppender(path)  # opens (and recovers) first
    with appender:
        appender.add(
            Landmark(appender.next_id, 0, np.eye(4), CAMERA, make_landmarks(1)[0].features)
        )
    assert len(LandmarkDatabase(path)) == 4
    connection = sqlite3.connect(path)
    assert connection.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    connection.close()
