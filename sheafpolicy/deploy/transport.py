"""How the processes of a deployment reach each other: a small ``Transport`` interface and its
ZeroMQ implementation (the choice and the alternatives: docs/deploy.md).

Every process (the simulator, each agent) owns one inbox, a ZeroMQ ``PULL`` socket bound at its
own endpoint (``tcp://HOST:PORT``), and one ``PUSH`` socket per peer it may send to, connected to
that peer's inbox. A packet (a list of :class:`~sheafpolicy.deploy.messages.Message`) is one
multipart message. ``PUSH`` sockets are ``IMMEDIATE``: a packet for a peer that is down is not
queued for later, it is *undeliverable* (counted) -- a consensus embedding is worth nothing once
its round is over.

What every transport does on receipt (:meth:`Transport.accept`): a frame that is not a
well-formed message, a message addressed to another receiver, or one from a sender that is not
on the allow-list (the agent's graph neighbours and the simulator) drops the whole packet and
counts it. Checking shapes and dtypes is the runtime's part (it knows what it expects).

Link faults (``sheafpolicy.deploy.faults``) act here, on what this process sends to a peer: a
dropped packet is never sent, a delayed one is handed to a delay line (a thread with its own
sockets, ZeroMQ sockets being single-threaded) that sends it when it is due.
"""

from __future__ import annotations

import abc
import heapq
import itertools
import queue
import threading
import time
import zlib
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import zmq

from sheafpolicy.deploy.faults import LinkFault
from sheafpolicy.deploy.messages import Message, MessageError, decode, encode

__all__ = ["COUNTERS", "Transport", "ZmqTransport"]

#: every counter a transport (and the runtime, through :meth:`Transport.count`) keeps
COUNTERS = ("sent_packets", "sent_bytes", "received_packets", "received_bytes", "not_neighbour", "wrong_receiver",
            "malformed", "bad_shape", "stale", "undeliverable", "link_dropped", "link_delayed")


class Transport(abc.ABC):
    """Packets between named processes. ``accept``: the senders this process takes packets from."""

    def __init__(self, name: str, accept: Iterable[str]):
        self.name, self.accept_from = name, frozenset(accept)
        self.counts = dict.fromkeys(COUNTERS, 0)
        self._lock = threading.Lock()

    def count(self, counter: str, n: int = 1) -> None:
        with self._lock:
            self.counts[counter] += n

    def accept(self, frames: Sequence[bytes]) -> list[Message] | None:
        """The packet in ``frames``, or None (counted) if any frame is malformed, addressed to another
        process or sent by one not on the allow-list."""
        try:
            packet = [decode(f) for f in frames]
        except MessageError:
            self.count("malformed")
            return None
        if not packet:
            self.count("malformed")
            return None
        if any(m.receiver != self.name for m in packet):
            self.count("wrong_receiver")
            return None
        if any(m.sender not in self.accept_from for m in packet):
            self.count("not_neighbour")
            return None
        self.count("received_packets")
        self.count("received_bytes", sum(len(f) for f in frames))
        return packet

    @abc.abstractmethod
    def send(self, receiver: str, packet: Sequence[Message]) -> bool:
        """Send now, never block; False if it cannot be delivered (peer down or its queue full)."""

    @abc.abstractmethod
    def recv(self, timeout: float | None) -> list[Message] | None:
        """The next accepted packet, waiting at most ``timeout`` seconds (None: forever)."""

    @abc.abstractmethod
    def wait_connected(self, receiver: str, timeout: float) -> bool:
        """Whether a connection to ``receiver`` is up within ``timeout`` seconds."""

    def start_episode(self, seed: int) -> None:
        """Reseed the link faults' draws for the episode of ``seed`` (no-op without link faults)."""

    @abc.abstractmethod
    def close(self) -> None: ...


class _DelayLine(threading.Thread):
    """Sends packets handed to it when they are due, through its own ``PUSH`` sockets."""

    def __init__(self, transport: "ZmqTransport"):
        super().__init__(name=f"delay-line-{transport.name}", daemon=True)
        self.transport, self.pending = transport, queue.Queue()
        self._order = itertools.count()

    def put(self, due: float, receiver: str, frames: list[bytes]) -> None:
        self.pending.put((due, next(self._order), receiver, frames))

    def stop(self) -> None:
        self.pending.put(None)
        self.join(timeout=5.0)

    def run(self) -> None:
        sockets = {peer: self.transport.push_socket(endpoint) for peer, endpoint in self.transport.peers.items()}
        heap: list = []
        try:
            while True:
                timeout = None if not heap else max(0.0, heap[0][0] - time.monotonic())
                try:
                    item = self.pending.get(timeout=timeout)
                    if item is None:
                        return
                    heapq.heappush(heap, item)
                except queue.Empty:
                    pass
                while heap and heap[0][0] <= time.monotonic():
                    _, _, receiver, frames = heapq.heappop(heap)
                    self.transport.push(sockets[receiver], frames)
        finally:
            for sock in sockets.values():
                sock.close(linger=0)


class ZmqTransport(Transport):
    """``ZmqTransport(name, listen, peers, accept, links)``: bind ``listen``, connect to ``peers
    {name: endpoint}``, take packets from ``accept``; ``links {peer: LinkFault}`` act on sends."""

    def __init__(self, name: str, listen: str, peers: Mapping[str, str], accept: Iterable[str],
                 links: Mapping[str, LinkFault] | None = None):
        super().__init__(name, accept)
        self.peers = dict(peers)
        self.links = {peer: fault for peer, fault in (links or {}).items() if fault.delay or fault.drop}
        unknown = sorted(set(self.links) - set(self.peers))
        if unknown:
            raise ValueError(f"{name}: link faults name {unknown[0]!r}, which is not one of its peers {sorted(self.peers)}")
        self.context = zmq.Context()
        self.inbox = self.context.socket(zmq.PULL)
        self.inbox.setsockopt(zmq.LINGER, 0)
        try:
            self.inbox.bind(listen)
        except zmq.ZMQError as exc:
            self.context.destroy(linger=0)
            raise ValueError(f"{name}: cannot listen on {listen}: {exc}") from None
        self.outboxes = {peer: self.push_socket(endpoint) for peer, endpoint in self.peers.items()}
        self._draws = {peer: np.random.default_rng(0) for peer in self.links}
        self._delay_line = _DelayLine(self) if any(f.delay for f in self.links.values()) else None
        if self._delay_line is not None:
            self._delay_line.start()

    def push_socket(self, endpoint: str) -> zmq.Socket:
        sock = self.context.socket(zmq.PUSH)
        for option, value in ((zmq.IMMEDIATE, 1), (zmq.LINGER, 0), (zmq.SNDHWM, 1000),
                              (zmq.RECONNECT_IVL, 20), (zmq.RECONNECT_IVL_MAX, 200)):
            sock.setsockopt(option, value)
        try:
            sock.connect(endpoint)
        except zmq.ZMQError as exc:
            sock.close(linger=0)
            raise ValueError(f"{self.name}: cannot connect to {endpoint}: {exc}") from None
        return sock

    def push(self, sock: zmq.Socket, frames: list[bytes]) -> bool:
        try:
            sock.send_multipart(frames, flags=zmq.NOBLOCK, copy=False)
        except zmq.Again:
            self.count("undeliverable")
            return False
        self.count("sent_packets")
        self.count("sent_bytes", sum(len(f) for f in frames))
        return True

    def start_episode(self, seed: int) -> None:
        self._draws = {peer: np.random.default_rng([int(seed), zlib.crc32(self.name.encode()), zlib.crc32(peer.encode())])
                       for peer in self.links}

    def send(self, receiver: str, packet: Sequence[Message]) -> bool:
        if receiver not in self.outboxes:
            raise ValueError(f"{self.name} has no connection to {receiver!r}; peers are {sorted(self.outboxes)}")
        frames = [encode(m) for m in packet]
        fault = self.links.get(receiver)
        if fault is not None:
            if fault.drop > 0 and self._draws[receiver].random() < fault.drop:
                self.count("link_dropped")
                return True  # lost on the way: the sender cannot tell
            if fault.delay > 0:
                self.count("link_delayed")
                self._delay_line.put(time.monotonic() + fault.delay, receiver, frames)
                return True
        return self.push(self.outboxes[receiver], frames)

    def recv(self, timeout: float | None) -> list[Message] | None:
        end = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:
            wait = -1 if end is None else max(0, round((end - time.monotonic()) * 1000))
            if not self.inbox.poll(wait):
                return None
            packet = self.accept(self.inbox.recv_multipart(flags=zmq.NOBLOCK))
            if packet is not None:
                return packet
            if end is not None and time.monotonic() >= end:
                return None

    def wait_connected(self, receiver: str, timeout: float) -> bool:
        return bool(self.outboxes[receiver].poll(max(0, round(timeout * 1000)), zmq.POLLOUT))

    def close(self) -> None:
        if self._delay_line is not None:
            self._delay_line.stop()
        for sock in (self.inbox, *self.outboxes.values()):
            sock.close(linger=0)
        self.context.term()
