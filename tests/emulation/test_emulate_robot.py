"""scripts/emulate_robot.sh and cloudvslam.emulation: the mechanism, never timing.

The tests need root, cgroup v1 (cpu and cpuacct) and ``ip netns``; without them they skip, and
fail under CI=true (``.ci/run`` runs as root). Every emulation they bring up uses a prefix made
for this test session, so a developer's own emulation (prefix ``cvs``) is never touched, and
each one is brought down even when a test fails.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import pytest
from testing.requirements import skip_or_fail

from cloudvslam.emulation import SCRIPT, EmulationSettings, RobotEmulation
from cloudvslam.errors import BackendError, ConfigError

CGROUP_ROOT = Path("/sys/fs/cgroup")
# Unique per session and short enough for readable names: cvst<pid><random>-robot, ...
SESSION_PREFIX = f"cvst{os.getpid()}{secrets.token_hex(2)}"
PAYLOAD_BYTES = 200_000

# Spins until its cgroup's nr_throttled and throttled_time grow (at most 1.5 s of CPU): on a
# machine so busy that the robot gets less than its quota anyway, a fixed amount of work may
# never be throttled; and the kernel may add the throttled time only at the next period.
BUSY_UNTIL_THROTTLED = """
import sys, time
def throttling():
    with open(sys.argv[1]) as cpu_stat:
        fields = dict(line.split()[:2] for line in cpu_stat)
    return int(fields["nr_throttled"]), int(fields["throttled_time"])
start = throttling()
def throttled():
    return all(now > then for now, then in zip(throttling(), start))
while not throttled() and time.process_time() < 1.5:
    for _ in range(10_000):
        pass
sys.exit(0 if throttled() else 3)
"""

# Echoes what one TCP client sends (after printing its port), then exits.
TCP_ECHO_SERVER = """
import socket, sys
server = socket.create_server((sys.argv[1], 0))
print(server.getsockname()[1], flush=True)
server.settimeout(60)
connection, _ = server.accept()
received = bytearray()
while chunk := connection.recv(1 << 16):
    received += chunk
connection.sendall(received)
connection.close()
"""

TCP_CLIENT = """
import socket, sys
payload = bytes(range(256)) * (int(sys.argv[3]) // 256)
connection = socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=60)
connection.sendall(payload)
connection.shutdown(socket.SHUT_WR)
echo = bytearray()
while chunk := connection.recv(1 << 16):
    echo += chunk
sys.exit(0 if echo == payload else 1)
"""

# Answers datagrams (after printing its port) until killed.
UDP_ECHO_SERVER = """
import socket, sys
server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
server.bind((sys.argv[1], 0))
print(server.getsockname()[1], flush=True)
while True:
    data, sender = server.recvfrom(65536)
    server.sendto(data, sender)
"""

# One datagram and its echo, sent again on loss (the link drops 0.1 %).
UDP_CLIENT = """
import socket, sys
client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
client.settimeout(0.5)
message = b"robot" * 200
for attempt in range(20):
    client.sendto(message, (sys.argv[1], int(sys.argv[2])))
    try:
        sys.exit(0 if client.recv(65536) == message else 1)
    except TimeoutError:
        continue
sys.exit(2)
"""


# --- fixtures and helpers --------------------------------------------------------------------


def missing_system_part() -> str | None:
    """Why the emulation cannot run here, or None."""
    if os.geteuid() != 0:
        return "the robot emulation needs root"
    if (
        not (CGROUP_ROOT / "cpu" / "cpu.cfs_quota_us").is_file()
        or not (CGROUP_ROOT / "cpuacct" / "cpuacct.usage").is_file()
    ):
        return f"no cgroup v1 cpu and cpuacct hierarchies under {CGROUP_ROOT}"
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            return f"{tool} (iproute2) is not installed"
    if subprocess.run(["ip", "netns", "list"], capture_output=True, check=False).returncode:
        return "`ip netns` does not work here"
    return None


@pytest.fixture
def system(request) -> None:
    """Skip (or under CI fail) unless root, cgroup v1 and `ip netns` are there."""
    reason = missing_system_part()
    if reason:
        skip_or_fail(reason)


@pytest.fixture(scope="session")
def emulation(request) -> Iterator[RobotEmulation]:
    """The default robot (a quarter core; 30 Mbit/s, 3 ms +- 1 ms, 0.1 % loss) for the session."""
    reason = missing_system_part()
    if reason:
        skip_or_fail(reason)
    robot = RobotEmulation(EmulationSettings(prefix=SESSION_PREFIX))
    try:
        try:
            robot.up()
        except BackendError as error:
            if "needs iptables" in str(error):  # neither netem nor the fallback here
                skip_or_fail(str(error))
            raise
        yield robot
    finally:
        robot.down()


@pytest.fixture
def own_prefix(system) -> Iterator[str]:
    """A prefix for a test that brings emulations up itself; always brought down after it."""
    prefix = f"{SESSION_PREFIX}-{secrets.token_hex(2)}"
    try:
        yield prefix
    finally:
        run_script("down", "--prefix", prefix)


def run_script(*arguments: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``emulate_robot.sh ARGUMENTS``, output captured, exit code not checked."""
    return subprocess.run(
        ["bash", str(SCRIPT), *arguments],
        capture_output=True,
        text=True,
        env=env,
        stdin=subprocess.DEVNULL,
        timeout=120,
        check=False,
    )


def status_of(prefix: str) -> dict:
    completed = run_script("status", "--prefix", prefix)
    assert completed.returncode == 0, completed.stderr
    return json.loads(completed.stdout)


@contextlib.contextmanager
def started(argv: Sequence[str], program: str) -> Iterator[subprocess.Popen]:
    """A process started from ``argv`` once it has become ``program`` (the script execs into
    it, keeping its pid); killed at the end of the block."""
    process = subprocess.Popen(
        argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, start_new_session=True
    )
    try:
        give_up = time.monotonic() + 20
        while Path(f"/proc/{process.pid}/cmdline").read_bytes().split(b"\0")[0] != program.encode():
            if process.poll() is not None or time.monotonic() > give_up:
                raise RuntimeError(f"{argv} did not become {program} (exit {process.poll()})")
            time.sleep(0.02)
        yield process
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait(10)


@contextlib.contextmanager
def server_in_cloud(emulation: RobotEmulation, source: str) -> Iterator[int]:
    """A Python server from ``source`` in the cloud namespace; yields the port it printed."""
    argv = emulation.command("cloud", [sys.executable, "-c", source, emulation.cloud_address])
    server = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        yield int(server.stdout.readline())
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(server.pid, signal.SIGKILL)
        server.wait(10)
        server.stdout.close()


def running(pid: int) -> bool:
    """Not exited (an exited process may linger as a zombie until pid 1 reaps it)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(") ", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state not in ("Z", "X")


def cgroup_paths(pid: int) -> dict[str, str]:
    """Controller -> cgroup path from /proc/PID/cgroup (v1 lines: ``2:cpu,cpuacct:/name``)."""
    paths = {}
    for line in Path(f"/proc/{pid}/cgroup").read_text().splitlines():
        _, controllers, path = line.split(":", 2)
        for controller in controllers.split(","):
            paths[controller] = path
    return paths


def cgroup_pids(directory: str) -> set[int]:
    return {int(pid) for pid in (Path(directory) / "cgroup.procs").read_text().split()}


def network_namespace_of(pid: int) -> int:
    return os.stat(f"/proc/{pid}/ns/net").st_ino


def named_namespace(name: str) -> int:
    return os.stat(f"/run/netns/{name}").st_ino


def in_namespace(namespace: str, *argv: str) -> str:
    return subprocess.run(
        ["ip", "netns", "exec", namespace, *argv], capture_output=True, text=True, check=True
    ).stdout


def bits_per_second(rate: str) -> float:
    """tc's rate units (30mbit, 30Mbit, 1.5gbit; bytes with 'bps'), decimal prefixes."""
    number, unit = re.fullmatch(r"([\d.]+)([a-zA-Z]*)", rate).groups()
    unit = unit.lower()
    scale = {"": 1, "k": 1e3, "m": 1e6, "g": 1e9, "t": 1e12}[unit.removesuffix("bit")[:1]]
    return float(number) * scale * (8 if unit.endswith("bps") else 1)


def microseconds(duration: str) -> float:
    number, unit = re.fullmatch(r"([\d.]+)(us|ms|s)", duration).groups()
    return float(number) * {"us": 1, "ms": 1e3, "s": 1e6}[unit]


# --- the CPU budget --------------------------------------------------------------------------


def test_a_robot_process_is_in_the_cgroup_and_the_robot_namespace(emulation):
    status = emulation.status()
    with started(emulation.command("robot", ["sleep", "60"]), "sleep") as process:
        assert process.pid in cgroup_pids(status["cpu"]["cpu_path"])
        assert process.pid in cgroup_pids(status["cpu"]["cpuacct_path"])
        paths = cgroup_paths(process.pid)
        assert paths["cpu"] == f"/{emulation.cgroup}"
        assert paths["cpuacct"] == f"/{emulation.cgroup}"
        assert network_namespace_of(process.pid) == named_namespace(status["robot"]["namespace"])
        assert process.pid in emulation.status()["cpu"]["pids"]


def test_a_busy_robot_is_throttled(emulation):
    before, used_before = emulation.throttling(), emulation.robot_cpu_seconds()
    cpu_stat = Path(emulation.status()["cpu"]["cpu_path"]) / "cpu.stat"
    subprocess.run(
        emulation.command("robot", [sys.executable, "-c", BUSY_UNTIL_THROTTLED, str(cpu_stat)]),
        check=True,
        timeout=60,
    )
    after = emulation.throttling()
    assert after.throttled_periods > before.throttled_periods
    assert after.throttled_ns > before.throttled_ns
    assert after.periods > before.periods
    # At least most of a 25 ms quota (the process clock also counts the script's start).
    assert emulation.robot_cpu_seconds() - used_before >= 0.01


@pytest.mark.parametrize(("role", "end"), [("camera", "robot"), ("cloud", "cloud")])
def test_camera_and_cloud_processes_are_not_charged_to_the_robot(emulation, role, end):
    status = emulation.status()
    with started(emulation.command(role, ["sleep", "60"]), "sleep") as process:
        assert process.pid not in cgroup_pids(status["cpu"]["cpu_path"])
        assert process.pid not in cgroup_pids(status["cpu"]["cpuacct_path"])
        assert cgroup_paths(process.pid)["cpu"] != f"/{emulation.cgroup}"
        assert network_namespace_of(process.pid) == named_namespace(status[end]["namespace"])


def test_a_camera_started_by_the_robot_leaves_the_cgroup(emulation):
    status = emulation.status()
    camera = " ".join(emulation.command("camera", ["sleep", "60"]))
    with started(emulation.command("robot", ["bash", "-c", f"exec {camera}"]), "sleep") as process:
        assert process.pid not in cgroup_pids(status["cpu"]["cpu_path"])
        assert network_namespace_of(process.pid) == named_namespace(status["robot"]["namespace"])


def test_run_passes_the_environment_and_the_exit_code(emulation):
    show = 'import os, sys; print(os.environ["CLOUDVSLAM_PROBE"]); sys.exit(7)'
    completed = subprocess.run(
        emulation.command("robot", [sys.executable, "-c", show]),
        env={**os.environ, "CLOUDVSLAM_PROBE": "seen"},
        capture_output=True,
        text=True,
        check=False,
    )
    assert (completed.returncode, completed.stdout.strip()) == (7, "seen")


# --- the link --------------------------------------------------------------------------------


def test_a_tcp_exchange_crosses_the_link_and_is_counted(emulation):
    before = emulation.link_counters()
    status_before = emulation.status()
    with server_in_cloud(emulation, TCP_ECHO_SERVER) as port:
        client = [sys.executable, "-c", TCP_CLIENT, emulation.cloud_address, str(port)]
        subprocess.run(
            emulation.command("robot", [*client, str(PAYLOAD_BYTES)]), check=True, timeout=120
        )
    after = emulation.link_counters()
    for direction in ("robot_to_cloud", "cloud_to_robot"):
        sent_before, sent_after = getattr(before, direction), getattr(after, direction)
        assert sent_after.bytes - sent_before.bytes >= PAYLOAD_BYTES
        assert sent_after.received_bytes - sent_before.received_bytes >= PAYLOAD_BYTES
        assert sent_after.packets > sent_before.packets
    if status_before["link"]["shaper"] == "nfqueue":  # the packets went through the delayer
        status_after = emulation.status()
        for direction in ("robot_to_cloud", "cloud_to_robot"):
            delayed_before = status_before[direction]["delayed_packets"]
            assert status_after[direction]["delayed_packets"] > delayed_before


def test_a_udp_exchange_crosses_the_link(emulation):
    before = emulation.link_counters()
    with server_in_cloud(emulation, UDP_ECHO_SERVER) as port:
        client = [sys.executable, "-c", UDP_CLIENT, emulation.cloud_address, str(port)]
        subprocess.run(emulation.command("robot", client), check=True, timeout=60)
    after = emulation.link_counters()
    assert after.robot_to_cloud.bytes - before.robot_to_cloud.bytes >= 1000
    assert after.cloud_to_robot.bytes - before.cloud_to_robot.bytes >= 1000


def test_the_link_is_shaped_on_both_ends_as_configured(emulation):
    settings, status = emulation.settings, emulation.status()
    for end in ("robot", "cloud"):
        namespace, device = status[end]["namespace"], status[end]["device"]
        qdisc = subprocess.run(
            ["tc", "-n", namespace, "qdisc", "show", "dev", device],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        rate = re.search(r"\brate (\S+)", qdisc)
        assert rate and bits_per_second(rate.group(1)) == bits_per_second(settings.rate), qdisc
        if status["link"]["shaper"] == "netem":
            assert re.search(r"qdisc netem \S+ root", qdisc), qdisc
            delay = re.search(r"\bdelay ([\d.]+u?m?s)(?:\s+([\d.]+u?m?s))?", qdisc)
            assert delay and microseconds(delay.group(1)) == microseconds(settings.delay)
            assert microseconds(delay.group(2) or "0us") == microseconds(settings.jitter)
            loss = re.search(r"\bloss ([\d.]+)%", qdisc)
            assert loss and float(loss.group(1)) == float(settings.loss.rstrip("%")), qdisc
            continue
        # The fallback: tbf on the egress; loss and delay for the packets coming in.
        assert re.search(r"qdisc tbf \S+ root", qdisc), qdisc
        rules = in_namespace(namespace, "iptables", "-t", "mangle", "-S", "PREROUTING")
        loss = re.search(rf"-i {device} .*--probability ([\d.]+).*cloudvslam-loss.*-j DROP", rules)
        assert loss, rules
        assert float(loss.group(1)) == pytest.approx(float(settings.loss.rstrip("%")) / 100)
        assert re.search(rf"-i {device} .*cloudvslam-delay.* -j NFQUEUE --queue-num 0", rules)
        delayer = status[end]["delayer_pid"]
        assert delayer is not None
        assert network_namespace_of(delayer) == named_namespace(namespace)
        arguments = Path(f"/proc/{delayer}/cmdline").read_bytes().decode().split("\0")
        delay_us = arguments[arguments.index("--delay-us") + 1]
        jitter_us = arguments[arguments.index("--jitter-us") + 1]
        assert int(delay_us) == microseconds(settings.delay)
        assert int(jitter_us) == microseconds(settings.jitter)
        queues = in_namespace(namespace, "cat", "/proc/net/netfilter/nfnetlink_queue").split()
        assert queues[0] == "0" and queues[1] != "0"  # queue 0, bound by a netlink peer


def test_the_addresses_are_the_subnet_hosts(emulation):
    status = emulation.status()
    assert (emulation.cloud_address, emulation.robot_address) == ("10.77.0.1", "10.77.0.2")
    for end in ("robot", "cloud"):
        namespace, device = status[end]["namespace"], status[end]["device"]
        addresses = in_namespace(namespace, "ip", "-o", "-4", "addr", "show", "dev", device)
        assert f"inet {status[end]['address']}/24 " in addresses


# --- up, down, status ------------------------------------------------------------------------


def test_up_and_down_twice_with_the_python_defaults(own_prefix):
    for _ in range(2):
        completed = run_script("up", "--prefix", own_prefix)
        assert completed.returncode == 0, completed.stderr
    status, defaults = status_of(own_prefix), EmulationSettings()
    assert status["up"]
    assert status["cpu"]["budget"] == defaults.budget
    assert (status["cpu"]["period_us"], status["cpu"]["quota_us"]) == (100000, 25000)
    link = status["link"]
    assert (link["rate"], link["delay"], link["jitter"], link["loss"], link["subnet"]) == (
        defaults.rate,
        defaults.delay,
        defaults.jitter,
        defaults.loss,
        defaults.subnet,
    )
    # A second `up` with other settings updates the running emulation; budgets > 1 core work.
    completed = run_script("up", "--prefix", own_prefix, "--budget", "1.5")
    assert completed.returncode == 0, completed.stderr
    assert status_of(own_prefix)["cpu"]["quota_us"] == 150000
    for _ in range(2):
        completed = run_script("down", "--prefix", own_prefix)
        assert completed.returncode == 0, completed.stderr
    assert not status_of(own_prefix)["up"]


def test_down_stops_what_is_left_and_removes_everything(own_prefix):
    addresses_before = subprocess.run(
        ["ip", "-o", "addr"], capture_output=True, text=True, check=True
    ).stdout
    emulation = RobotEmulation(EmulationSettings(prefix=own_prefix))
    status = emulation.up()
    with (
        started(emulation.command("robot", ["sleep", "300"]), "sleep") as robot,
        started(emulation.command("cloud", ["sleep", "300"]), "sleep") as cloud,
    ):
        emulation.down()
        assert robot.wait(10) != 0 and cloud.wait(10) != 0
    namespaces = subprocess.run(
        ["ip", "netns", "list"], capture_output=True, text=True, check=True
    ).stdout.split()
    assert status["robot"]["namespace"] not in namespaces
    assert status["cloud"]["namespace"] not in namespaces
    assert not Path(status["cpu"]["cpu_path"]).exists()
    assert not Path(status["cpu"]["cpuacct_path"]).exists()
    assert not Path(status["state_file"]).exists()
    for end in ("robot", "cloud"):
        if status[end]["delayer_pid"] is not None:
            assert not running(status[end]["delayer_pid"])
    addresses_after = subprocess.run(
        ["ip", "-o", "addr"], capture_output=True, text=True, check=True
    ).stdout
    assert addresses_after == addresses_before


def test_down_when_nothing_is_up(own_prefix):
    completed = run_script("down", "--prefix", own_prefix)
    assert completed.returncode == 0, completed.stderr
    assert status_of(own_prefix) == {
        "up": False,
        "prefix": own_prefix,
        "state_file": f"/run/cloudvslam-robot-{own_prefix}.env",
        "namespaces": False,
        "cgroup": False,
    }


def test_run_when_nothing_is_up_is_one_clear_line(own_prefix):
    completed = run_script("run", "--prefix", own_prefix, "robot", "--", "true")
    assert completed.returncode == 1
    assert completed.stderr.count("\n") == 1 and "is up" in completed.stderr


@pytest.mark.parametrize(
    "arguments",
    [
        ["up", "--bogus"],
        ["up", "--budget", "lots"],
        ["up", "--loss", "5"],
        ["up", "--jitter", "9ms"],
        ["run", "robot"],
        ["run", "arm", "--", "true"],
        ["status", "--rate", "1mbit"],
        ["frobnicate"],
        [],
    ],
)
def test_a_wrong_option_is_a_usage_error(arguments):
    completed = run_script(*arguments)
    assert completed.returncode == 2
    assert completed.stderr.splitlines()[-1].startswith("usage: emulate_robot.sh up ")


def test_help_describes_every_command():
    completed = run_script("--help")
    assert completed.returncode == 0
    for command in ("up", "run", "status", "down", "--budget", "--prefix"):
        assert command in completed.stdout


def test_not_root_is_one_clear_line():
    argv = ["bash", str(SCRIPT), "status"]
    if os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.skip("setpriv (util-linux) is not installed")
        argv = ["setpriv", "--reuid", "65534", "--regid", "65534", "--clear-groups", *argv]
    completed = subprocess.run(argv, capture_output=True, text=True, check=False)
    assert completed.returncode == 1
    assert completed.stderr.count("\n") == 1 and "must run as root" in completed.stderr


def test_missing_cgroup_v1_is_one_clear_line(system, tmp_path):
    completed = run_script("status", env={**os.environ, "CLOUDVSLAM_CGROUP_ROOT": str(tmp_path)})
    assert completed.returncode == 1
    assert completed.stderr.count("\n") == 1 and "cgroup v1" in completed.stderr


# --- the Python wrapper ----------------------------------------------------------------------


def test_the_wrapper_rejects_wrong_settings_and_roles():
    with pytest.raises(ConfigError, match="budget"):
        RobotEmulation(EmulationSettings(budget=0)).up()
    with pytest.raises(ConfigError, match="--loss"):  # the script's check, exit code 2
        RobotEmulation(EmulationSettings(loss="a lot", prefix="cvst-unused")).up()
    with pytest.raises(ConfigError, match="role"):
        RobotEmulation().command("arm", ["true"])
    with pytest.raises(ConfigError, match="no command"):
        RobotEmulation().command("robot", [])


def test_the_wrapper_needs_the_emulation_up(own_prefix):
    with pytest.raises(BackendError, match="not up"):
        RobotEmulation(EmulationSettings(prefix=own_prefix)).robot_cpu_seconds()


def test_the_context_manager_brings_it_down_after_an_error(own_prefix):
    settings = EmulationSettings(prefix=own_prefix, budget=0.5, delay="1ms", jitter="0ms")
    with pytest.raises(RuntimeError, match="inside"), RobotEmulation(settings) as emulation:
        status = emulation.status()
        assert status["up"] and status["cpu"]["quota_us"] == 50000
        assert status["link"]["delay"] == "1ms"
        raise RuntimeError("inside the emulation")
    assert not status_of(own_prefix)["up"]
