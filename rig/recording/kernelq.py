"""A SocketCAN socket's kernel receive queue: its depth, and the frames the kernel dropped.

The kernel queues each received frame on the socket until ``recv`` takes it; a frame that
does not fit in ``SO_RCVBUF`` (counted in skb memory: 768 bytes a classic frame on x86-64,
not its 16) is dropped and counted in the socket's ``sk_drops``.  ``SO_MEMINFO`` reads that counter without
touching the ancillary data of ``recvmsg`` (python-can's receive takes exactly one: the
timestamp), which ``SO_RXQ_OVFL`` would change.  Other buses (the embedded one, hardware
drivers) have no such socket: every function here then does nothing and says ``None``.
"""

from __future__ import annotations

import logging
import socket
import struct
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

# Python's socket module names neither: asm-generic's values (x86, arm, powerpc, mips, riscv)
SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55)  # Linux >= 4.6
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
# struct sk_meminfo (include/uapi/linux/sock_diag.h): SK_MEMINFO_RMEM_ALLOC .. SK_MEMINFO_DROPS
_MEMINFO = struct.Struct("=9I")
_RMEM_ALLOC, _RCVBUF, _DROPS = 0, 1, 8
FRAME_BYTES = 768  # skb memory a queued classic CAN frame takes (x86-64)


@dataclass(frozen=True)
class QueueInfo:
    """One reading of the socket's receive side (bytes of skb memory, frames dropped)."""

    queued_bytes: int
    rcvbuf_bytes: int
    drops: int

    @property
    def frames(self) -> int:
        """Classic frames the buffer holds."""
        return self.rcvbuf_bytes // FRAME_BYTES


def can_socket(bus: Any) -> socket.socket | None:
    """The bus's kernel socket (python-can's socketcan bus), else ``None``."""
    sock = getattr(bus, "socket", None)
    return sock if isinstance(sock, socket.socket) else None


def deepen(bus: Any, nbytes: int) -> int | None:
    """Ask for an ``nbytes`` receive buffer on the bus's socket; the size the kernel granted
    (it doubles a request for its own bookkeeping).

    ``SO_RCVBUFFORCE`` (root, or CAP_NET_ADMIN) passes ``net.core.rmem_max``; unprivileged,
    ``SO_RCVBUF`` is capped at it.  Best effort: a refusal is logged, never raised.
    """
    sock = can_socket(bus)
    if sock is None:
        return None
    for name, opt in (("SO_RCVBUFFORCE", SO_RCVBUFFORCE), ("SO_RCVBUF", socket.SO_RCVBUF)):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, nbytes)
            break
        except OSError as exc:
            log.debug("%s %d refused on the CAN socket: %s", name, nbytes, exc)
    granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    if granted < nbytes:
        log.debug("CAN socket receive buffer %d bytes, not the %d asked for", granted, nbytes)
    return granted


def read(bus: Any) -> QueueInfo | None:
    """The socket's queue depth, buffer size and drop count; ``None`` without a socket."""
    sock = can_socket(bus)
    if sock is None:
        return None
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, _MEMINFO.size)
    except OSError as exc:
        log.debug("SO_MEMINFO unavailable on the CAN socket: %s", exc)
        return None
    values = _MEMINFO.unpack_from(raw.ljust(_MEMINFO.size, b"\0"))
    return QueueInfo(values[_RMEM_ALLOC], values[_RCVBUF], values[_DROPS])
