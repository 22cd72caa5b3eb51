"""MAVLink 2 message signing: key files and set-up of a pymavlink parser (no network I/O).

With signing on, every outgoing packet carries a SHA-256-based signature (6 bytes) over
the packet, a 48-bit timestamp and the link id, and every incoming packet must carry a
valid one: ``allow_unsigned_callback`` returns False for every message, so unsigned and
wrongly signed packets are rejected by the parser (they surface as ``BAD_DATA`` with
reason "Invalid signature" and are counted by the link, never dispatched).
"""
from __future__ import annotations

import os
import types

from pymavlink import mavutil

__all__ = ['SIGNING_KEY_LEN', 'load_signing_key', 'apply_signing']

SIGNING_KEY_LEN = 32


def load_signing_key(path: str | os.PathLike) -> bytes:
    """Read a 32-byte signing key: the file holds either the 32 raw bytes or 64 hex digits.

    Raises ValueError naming the file if it holds neither.
    """
    with open(path, 'rb') as fh:
        data = fh.read()
    if len(data) == SIGNING_KEY_LEN:
        return bytes(data)
    text = data.strip()
    if len(text) == 2 * SIGNING_KEY_LEN:
        try:
            return bytes.fromhex(text.decode('ascii'))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ValueError(f'signing key file {os.fspath(path)!r} must hold {SIGNING_KEY_LEN} raw '
                     f'bytes or {2 * SIGNING_KEY_LEN} hex digits, got {len(data)} bytes')


def _reject_unsigned(_mav, _msg_id) -> bool:
    return False


def apply_signing(mav, key: bytes, link_id: int = 0, initial_timestamp: int | None = None) -> None:
    """Turn on signing (outgoing) and signature checking (incoming) on a pymavlink ``MAVLink``.

    Uses pymavlink's own ``mavfile.setup_signing`` (which only touches ``.mav.signing``),
    with ``allow_unsigned_callback`` returning False so nothing unsigned gets through.
    ``initial_timestamp`` (10 µs units since 2015-01-01) defaults to the wall clock.
    """
    key = bytes(key)
    if len(key) != SIGNING_KEY_LEN:
        raise ValueError(f'signing key must be {SIGNING_KEY_LEN} bytes, got {len(key)}')
    if not (isinstance(link_id, int) and 0 <= link_id <= 255):
        raise ValueError(f'signing link_id must be an integer in [0, 255], got {link_id!r}')
    mavutil.mavfile.setup_signing(types.SimpleNamespace(mav=mav), key, sign_outgoing=True,
                                  allow_unsigned_callback=_reject_unsigned,
                                  initial_timestamp=initial_timestamp, link_id=link_id)
