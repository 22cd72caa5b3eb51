"""What the two MAVLink ends (our link and the test vehicle) share about their transport.

Both own a transport in ``self._conn`` — a pymavlink ``mavutil`` connection made from a
URL, or an injected object with ``recv()``/``write()``/``close()`` (tests) — and a parser
in ``self._mav``; both open it with an explicit ``open()`` (no I/O in constructors) and
close it with ``close()``, also as a context manager.
"""
from __future__ import annotations

import errno
import socket

#: Largest UDP payload read at once (a MAVLink 2 frame is at most 280 bytes; PX4 sends
#: one frame per datagram).
UDP_MAX_DATAGRAM = 65535
#: Foreign datagrams dropped in one read at most (a flood cannot hold the reader).
FOREIGN_DROPS_PER_READ = 4096


def mavutil_connection(url: str, source_system: int, source_component: int):
    """A transport for ``url``: ``udpin:HOST:PORT`` is a :class:`UdpPartnerServer` (it
    answers one partner only); anything else (``udpout:…``, ``tcp:…``, serial) a pymavlink
    ``mavutil`` connection."""
    if url.startswith('udpin:'):
        host, _, port = url[len('udpin:'):].rpartition(':')
        if not host or not port.isdigit():
            raise ValueError(f'udpin URL must be udpin:HOST:PORT, got {url!r}')
        return UdpPartnerServer(host, int(port))
    from pymavlink import mavutil
    return mavutil.mavlink_connection(url, source_system=source_system,
                                      source_component=source_component, autoreconnect=False)


def bound_udp_socket(host: str, port: int, reuse_address: bool = False) -> socket.socket:
    """A non-blocking UDP socket bound to (host, port) (port 0: any free one); closed
    again if the bind fails (the OSError propagates)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        if reuse_address:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, int(port)))
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return sock


class UdpPartnerServer:
    """A bound UDP socket that sends to one partner address only.

    pymavlink's ``udpin`` adds every source address it ever hears from as a client and
    sends every packet to all of them: any local process can then receive the setpoint
    stream, and N senders multiply our traffic N times. This transport instead sends
    nothing until :meth:`lock` names the partner (the owner locks it to the address of
    the vehicle's first HEARTBEAT), then sends to that address only and drops datagrams
    from any other address unread (``foreign_datagrams`` counts them).

    ``recv_from()`` → ``(bytes, address)``, ``(b'', None)`` when nothing is pending;
    ``recv()`` → bytes; ``write(bytes)``; ``close()``; ``fd`` for select().
    """

    def __init__(self, host: str, port: int):
        sock = bound_udp_socket(host, port, reuse_address=True)
        self._sock = sock
        self.fd = sock.fileno()
        self.address = sock.getsockname()
        #: the partner's (host, port) once locked, else None
        self.partner: tuple | None = None
        self.foreign_datagrams = 0     # received from another address after the lock
        self.unaddressed_writes = 0    # writes before the lock (sent nowhere)

    def lock(self, address) -> None:
        """Send to ``address`` only and accept datagrams from it only, from now on."""
        self.partner = (str(address[0]), int(address[1]))

    def recv_from(self):
        for _ in range(FOREIGN_DROPS_PER_READ):
            try:
                data, addr = self._sock.recvfrom(UDP_MAX_DATAGRAM)
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                    return b'', None
                raise
            if self.partner is not None and addr != self.partner:
                self.foreign_datagrams += 1
                continue
            return data, addr
        return b'', None               # a flood: the rest waits for the next read

    def recv(self, n=None) -> bytes:
        return self.recv_from()[0]

    def write(self, buf) -> None:
        if self.partner is None:
            self.unaddressed_writes += 1
            return
        try:
            self._sock.sendto(buf, self.partner)
        except BlockingIOError:
            pass                       # socket buffer full: drop, as UDP would

    def close(self) -> None:
        self._sock.close()


class TransportOwner:
    """Mixin: ``fileno()``, ``_close_transport()`` and ``with`` for ``open()``/``close()``."""

    _conn = None
    _mav = None

    def fileno(self) -> int | None:
        """The transport's file descriptor, to wait on (None: closed, or a transport
        without one, e.g. an injected in-memory pair)."""
        conn = self._conn
        fd = getattr(conn, 'fd', None)
        if fd is None and hasattr(conn, 'port') and hasattr(conn.port, 'fileno'):
            fd = conn.port.fileno()
        return fd if isinstance(fd, int) and fd >= 0 else None

    def _close_transport(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
        self._conn = None
        self._mav = None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()
