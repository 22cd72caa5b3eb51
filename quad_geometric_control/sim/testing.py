"""Test utilities for the MAVLink layer: in-memory transports and free loopback ports.

Used by this package's tests and meant for the tests of code built on top of it (the ROS
bridge node): a :class:`MemoryTransport` pair stands in for a UDP link, so a
:class:`~quad_geometric_control.mavlink.connection.MavlinkLink` and a
:class:`~quad_geometric_control.sim.vehicle_endpoint.VehicleEndpoint` can talk with
no socket at all, deterministically.
"""
from __future__ import annotations

import socket
from collections import deque

__all__ = ['MemoryTransport', 'memory_pipe', 'free_udp_port']


class MemoryTransport:
    """One end of an in-memory datagram link: ``write`` queues to the peer, ``recv`` pops.

    ``drop_outgoing`` (bool) silently discards what this end writes (a dead transmitter);
    ``sent`` keeps every datagram written (for byte-level assertions).
    """

    def __init__(self):
        self.peer: MemoryTransport | None = None
        self.inbox: deque[bytes] = deque()
        self.sent: list[bytes] = []
        self.drop_outgoing = False
        self.closed = False

    def write(self, buf) -> None:
        data = bytes(buf)
        self.sent.append(data)
        if not self.drop_outgoing and self.peer is not None and not self.peer.closed:
            self.peer.inbox.append(data)

    def recv(self, n=None) -> bytes:
        return self.inbox.popleft() if self.inbox else b''

    def inject(self, data: bytes) -> None:
        """Deliver bytes to this end as if they came from the wire."""
        self.inbox.append(bytes(data))

    def close(self) -> None:
        self.closed = True


def memory_pipe() -> tuple[MemoryTransport, MemoryTransport]:
    """Two connected :class:`MemoryTransport` ends."""
    a, b = MemoryTransport(), MemoryTransport()
    a.peer, b.peer = b, a
    return a, b


def free_udp_port(host: str = '127.0.0.1') -> int:
    """A UDP port that was free on ``host`` a moment ago (bind to 0, read, close)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((host, 0))
        return s.getsockname()[1]
    finally:
        s.close()
