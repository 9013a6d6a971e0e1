"""The delay daemon of the nfqueue shaper: a WiFi link's latency where the kernel has no netem.

``python -m cloudvslam.emulation delay`` (started by scripts/emulate_robot.sh in each
namespace) holds every packet coming in that an iptables rule sends to a netfilter queue for
the configured delay plus uniform jitter, and releases them in order.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import errno
import logging
import os
import random
import select
import signal
import socket
import struct
import time
from collections.abc import Sequence
from pathlib import Path

from cloudvslam.errors import BackendError, ConfigError

logger = logging.getLogger(__name__)


# --- the delay daemon of the nfqueue shaper --------------------------------------------------

# nfnetlink_queue (linux/netfilter/nfnetlink_queue.h); its fields are big-endian.
NETLINK_NETFILTER = 12
SO_RCVBUFFORCE = 33
NFNL_SUBSYS_QUEUE = 3
NFQNL_MSG_PACKET = 0
NFQNL_MSG_CONFIG = 2
NFQNL_MSG_VERDICT_BATCH = 3
NFQA_PACKET_HDR = 1
NFQA_VERDICT_HDR = 2
NFQA_CFG_CMD = 1
NFQA_CFG_PARAMS = 2
NFQA_CFG_QUEUE_MAXLEN = 3
NFQA_CFG_MASK = 4
NFQA_CFG_FLAGS = 5
NFQNL_CFG_CMD_BIND = 1
NFQNL_COPY_META = 1
NFQA_CFG_F_GSO = 4  # hand over GSO super-packets whole instead of segmenting them first
NF_ACCEPT = 1
NLM_F_REQUEST = 1
NLM_F_ACK = 4
NLMSG_ERROR = 2
NETLINK_HEADER = struct.Struct("=IHHII")
ATTRIBUTE_HEADER = struct.Struct("=HH")
QUEUE_LENGTH = 10_000  # packets held at once; beyond it the kernel drops (a full WiFi buffer)


class _StopSignal(BaseException):
    """SIGTERM or SIGINT: leave the loop (the kernel drops what the queue still holds)."""


class PacketDelayer:
    """Holds each packet of a netfilter queue ``delay_ns`` +- ``jitter_ns``, then releases it.

    The delay of each packet is uniform in ``[delay - jitter, delay + jitter]``, like netem's
    default, but a packet never leaves before the one queued ahead of it (as with netem's
    ``rate``), so the link does not reorder. Packets are released by batch verdicts: one
    message accepts every packet up to an id, which also frees a packet whose notification a
    full socket buffer lost.

    Args:
        queue: the netfilter queue number (``-j NFQUEUE --queue-num N`` in the iptables rule).
        delay_ns: mean one-way delay in nanoseconds.
        jitter_ns: half-width of the uniform jitter in nanoseconds (at most ``delay_ns``).
        seed: seed of the jitter's random numbers.
    """

    def __init__(self, queue: int, delay_ns: int, jitter_ns: int, seed: int | None = None) -> None:
        if not 0 <= jitter_ns <= delay_ns:
            raise ConfigError(
                f"jitter {jitter_ns} ns must lie within 0 and the delay {delay_ns} ns"
            )
        self.queue = queue
        self.delay_ns = delay_ns
        self.jitter_ns = jitter_ns
        self._random = random.Random(seed)
        self._socket: socket.socket | None = None
        self._pending: collections.deque[tuple[int, int]] = collections.deque()
        self._last_release_ns = 0

    def bind(self) -> None:
        """Takes over the queue of the current network namespace; its packets wait from now.

        Raises:
            BackendError: the queue is taken by another program, or netlink is unavailable.
        """
        try:
            sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, NETLINK_NETFILTER)
            with contextlib.suppress(OSError):  # a larger buffer where root allows it
                sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 8 << 20)
            sock.bind((0, 0))
            config = [
                _attribute(NFQA_CFG_CMD, struct.pack("!BxH", NFQNL_CFG_CMD_BIND, socket.AF_INET)),
                _attribute(NFQA_CFG_PARAMS, struct.pack("!IB", 0, NFQNL_COPY_META)),
                _attribute(NFQA_CFG_QUEUE_MAXLEN, struct.pack("!I", QUEUE_LENGTH)),
                _attribute(NFQA_CFG_MASK, struct.pack("!I", NFQA_CFG_F_GSO)),
                _attribute(NFQA_CFG_FLAGS, struct.pack("!I", NFQA_CFG_F_GSO)),
            ]
            sock.send(_message(NFQNL_MSG_CONFIG, self.queue, config, NLM_F_REQUEST | NLM_F_ACK))
            reply = sock.recv(65536)
        except OSError as error:
            raise BackendError(f"cannot open netfilter queue {self.queue}: {error}") from None
        if NETLINK_HEADER.unpack_from(reply)[1] == NLMSG_ERROR:
            (code,) = struct.unpack_from("=i", reply, NETLINK_HEADER.size)
            if code != 0:
                sock.close()
                raise BackendError(
                    f"cannot bind netfilter queue {self.queue}: {os.strerror(-code)}"
                )
        sock.setblocking(False)
        self._socket = sock

    def run(self, realtime: bool = False) -> None:
        """Holds and releases packets until SIGTERM or SIGINT.

        Args:
            realtime: run at the lowest real-time priority (SCHED_FIFO 1, root only), so that
                a busy machine does not add its scheduling latency to the link's delay.
        """
        if self._socket is None:
            self.bind()
        if realtime:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            except OSError as error:
                logger.warning("no real-time priority (%s): delays grow on a busy machine", error)
        for signal_number in (signal.SIGTERM, signal.SIGINT):
            signal.signal(signal_number, _raise_stop)
        try:
            while True:
                self._wait_and_receive()
                self._release_due(time.monotonic_ns())
        except _StopSignal:
            logger.info("stopping; %d packets still held are dropped", len(self._pending))

    def _bound_socket(self) -> socket.socket:
        """The queue's netlink socket, which ``bind()`` opens."""
        if self._socket is None:
            raise BackendError(f"netfilter queue {self.queue} is not bound: call bind() first")
        return self._socket

    def _wait_and_receive(self) -> None:
        timeout = None
        if self._pending:
            timeout = max(0.0, (self._pending[0][0] - time.monotonic_ns()) / 1e9)
        readable, _, _ = select.select([self._bound_socket()], [], [], timeout)
        if readable:
            self._receive()

    def _receive(self) -> None:
        while True:
            try:
                data = self._bound_socket().recv(1 << 20)
            except BlockingIOError:
                return
            except OSError as error:
                if error.errno != errno.ENOBUFS:
                    raise
                # The kernel lost notifications; the next batch verdict frees those packets.
                logger.warning("netlink buffer overrun: some packets leave early")
                continue
            arrival_ns = time.monotonic_ns()
            for packet_id in _packet_ids(data):
                self._hold(packet_id, arrival_ns)

    def _hold(self, packet_id: int, arrival_ns: int) -> None:
        delay_ns = self.delay_ns
        if self.jitter_ns:
            delay_ns += self._random.randint(-self.jitter_ns, self.jitter_ns)
        release_ns = max(self._last_release_ns, arrival_ns + delay_ns)
        self._last_release_ns = release_ns
        self._pending.append((release_ns, packet_id))

    def _release_due(self, now_ns: int) -> None:
        last_id = None
        while self._pending and self._pending[0][0] <= now_ns:
            last_id = self._pending.popleft()[1]
        if last_id is not None:
            verdict = _attribute(NFQA_VERDICT_HDR, struct.pack("!II", NF_ACCEPT, last_id))
            self._bound_socket().send(_message(NFQNL_MSG_VERDICT_BATCH, self.queue, [verdict]))


def _raise_stop(signal_number: int, frame: object) -> None:
    raise _StopSignal


def _attribute(kind: int, payload: bytes) -> bytes:
    header = ATTRIBUTE_HEADER.pack(ATTRIBUTE_HEADER.size + len(payload), kind)
    return header + payload + b"\0" * (-len(payload) % 4)


def _message(kind: int, queue: int, attributes: list[bytes], flags: int = NLM_F_REQUEST) -> bytes:
    # nfgenmsg: family, version 0, then the queue number as the resource id.
    body = struct.pack("!BBH", socket.AF_UNSPEC, 0, queue) + b"".join(attributes)
    message_type = (NFNL_SUBSYS_QUEUE << 8) | kind
    return NETLINK_HEADER.pack(NETLINK_HEADER.size + len(body), message_type, flags, 0, 0) + body


def _packet_ids(data: bytes) -> list[int]:
    """Packet ids of the NFQNL_MSG_PACKET messages in one netlink read."""
    packet_ids = []
    offset = 0
    while offset + NETLINK_HEADER.size <= len(data):
        length, kind = NETLINK_HEADER.unpack_from(data, offset)[:2]
        if length < NETLINK_HEADER.size:
            break
        if kind == (NFNL_SUBSYS_QUEUE << 8) | NFQNL_MSG_PACKET:
            position = offset + NETLINK_HEADER.size + 4  # after the nfgenmsg
            while position + ATTRIBUTE_HEADER.size <= offset + length:
                attribute_length, attribute_kind = ATTRIBUTE_HEADER.unpack_from(data, position)
                if attribute_length < ATTRIBUTE_HEADER.size:
                    break
                if attribute_kind & 0x3FFF == NFQA_PACKET_HDR:  # without the nla flag bits
                    packet_ids.append(struct.unpack_from("!I", data, position + 4)[0])
                    break
                position += (attribute_length + 3) & ~3
        offset += (length + 3) & ~3
    return packet_ids


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m cloudvslam.emulation delay ...``: the delay daemon the script starts."""
    parser = argparse.ArgumentParser(prog="python -m cloudvslam.emulation")
    commands = parser.add_subparsers(dest="command", required=True)
    delay = commands.add_parser("delay", help="hold the packets of a netfilter queue")
    delay.add_argument("--queue", type=int, default=0)
    delay.add_argument("--delay-us", type=int, required=True)
    delay.add_argument("--jitter-us", type=int, default=0)
    delay.add_argument("--seed", type=int, default=None)
    delay.add_argument("--pid-file", type=Path, default=None, help="written once bound")
    delay.add_argument("--realtime", action="store_true", help="SCHED_FIFO priority 1")
    arguments = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    try:
        delayer = PacketDelayer(
            arguments.queue, arguments.delay_us * 1000, arguments.jitter_us * 1000, arguments.seed
        )
        delayer.bind()
    except (ConfigError, BackendError) as error:
        logger.error("%s", error)
        return 1
    if arguments.pid_file is not None:
        arguments.pid_file.write_text(f"{os.getpid()}\n")
    logger.info(
        "holding queue %d: %d us +- %d us", arguments.queue, arguments.delay_us, arguments.jitter_us
    )
    try:
        delayer.run(realtime=arguments.realtime)
    finally:
        if arguments.pid_file is not None:
            with contextlib.suppress(FileNotFoundError):
                arguments.pid_file.unlink()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
