"""What the two MAVLink ends (our link and the test vehicle) share about their transport.

Both own a transport in ``self._conn`` — a pymavlink ``mavutil`` connection made from a
URL, or an injected object with ``recv()``/``write()``/``close()`` (tests) — and a parser
in ``self._mav``; both open it with an explicit ``open()`` (no I/O in constructors) and
close it with ``close()``, also as a context manager.
"""
from __future__ import annotations


def mavutil_connection(url: str, source_system: int, source_component: int):
    """A pymavlink connection for ``url`` (``udpin:…``, ``udpout:…``, ``tcp:…``, serial)."""
    from pymavlink import mavutil
    return mavutil.mavlink_connection(url, source_system=source_system,
                                      source_component=source_component, autoreconnect=False)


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
