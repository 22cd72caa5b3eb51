"""The vehicle end of a PX4 SITL MAVLink UDP link, as PX4 runs it (a test fixture).

PX4's ``mavlink`` module in UDP mode (``mavlink_main.cpp``, ``mavlink_receiver.cpp``,
release/1.14) binds its own port (SITL's offboard link: 14580 + instance) and sends to a
partner address that starts as ``127.0.0.1:<remote port>`` (14540 + instance). The first
datagram it receives *locks* the partner: from then on PX4 sends to the address and port
that datagram came from, for the rest of its life ("partner IP: ..." in its log). It does
not filter what it reads: after the lock, datagrams from any address are parsed. So if
another program talks to PX4's port before the companion does, the telemetry goes to that
program, and the companion on 14540 hears nothing.

:class:`Px4UdpLink` does the same, for :class:`~.vehicle_endpoint.VehicleEndpoint`, so that
tests without PX4 see what PX4 would do. It has the transport interface of
:mod:`quad_geometric_control.mavlink.transport`: ``recv()``, ``write()``, ``close()``, ``fd``.
"""
from __future__ import annotations

import errno
import logging

from ..mavlink.transport import UDP_MAX_DATAGRAM, bound_udp_socket

__all__ = ['Px4UdpLink']

_log = logging.getLogger(__name__)


class Px4UdpLink:
    """A bound UDP socket that sends to ``remote`` until the first datagram arrives, then
    to that datagram's source for good (PX4's partner lock).

    host : the address to bind and, until the lock, to send to (loopback).
    remote_port : where to send before the lock (the companion's port, PX4: 14540 + i).
    local_port : the port to bind (PX4: 14580 + i; 0 = any free port).

    ``partner`` is the (host, port) sent to; ``locked`` tells whether a datagram fixed it;
    ``address`` is the bound (host, port).
    """

    def __init__(self, host: str, remote_port: int, local_port: int = 0):
        sock = bound_udp_socket(host, local_port)
        self._sock = sock
        self.fd = sock.fileno()
        self.address = sock.getsockname()
        self.partner: tuple = (host, int(remote_port))
        self.locked = False

    def recv(self, n=None) -> bytes:
        try:
            data, addr = self._sock.recvfrom(UDP_MAX_DATAGRAM)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                return b''
            raise
        if not self.locked:
            self.partner, self.locked = (str(addr[0]), int(addr[1])), True
            _log.info('vehicle link: partner %s:%d locked (the first datagram received)',
                      *self.partner)
        return data

    def write(self, buf) -> None:
        try:
            self._sock.sendto(buf, self.partner)
        except (BlockingIOError, ConnectionRefusedError):
            pass                        # buffer full, or nobody listening: UDP drops it

    def close(self) -> None:
        self._sock.close()
