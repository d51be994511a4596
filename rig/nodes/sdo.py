"""A sans-IO CiA 301 SDO server over a ``canopen`` object dictionary.

    server = SdoServer(od, store)          # store: read(var) / write(var, value)
    reply = server.on_request(data)        # 8 bytes to send on 0x580 + node, or None

Expedited and segmented upload and download; block transfers are refused
(abort 0x05040001, as CiA 301 allows).  The dictionary (access, type, limits)
comes from the EDS through ``canopen.import_od``; the values from ``store``.
Why not ``canopen.LocalNode``'s ``SdoServer``: it needs a network object, and
on malformed requests (a segment with no transfer open, a frame shorter than 4
bytes) it raises out of its handler instead of answering with an abort; it
also checks no value range and only checks write access after the last
segment.  This server never raises: every 8-byte request gets one reply
(frames of another length are ignored, as CANopenNode does).
"""

from __future__ import annotations

import struct
from typing import Any, Protocol

from canopen import SdoAbortedError
from canopen.objectdictionary import ODVariable, ObjectDictionary
from canopen.objectdictionary.datatypes import NUMBER_TYPES

# abort codes (CiA 301 table 22)
TOGGLE_NOT_ALTERNATED = 0x05030000
COMMAND_SPECIFIER = 0x05040001
WRITE_ONLY = 0x06010001
READ_ONLY = 0x06010002
NO_OBJECT = 0x06020000
LENGTH = 0x06070010
NO_SUBINDEX = 0x06090011
VALUE_RANGE = 0x06090030
GENERAL = 0x08000000

_HEAD = struct.Struct("<BHB")
_ABORT = struct.Struct("<BHBL")


class ObjectStore(Protocol):
    def read(self, var: ODVariable) -> Any: ...        # None: the dictionary's default
    def write(self, var: ODVariable, value: Any) -> None: ...  # may raise SdoAbortedError


class SdoServer:
    """One SDO server channel; the state of at most one segmented transfer."""

    def __init__(self, od: ObjectDictionary, store: ObjectStore) -> None:
        self.od = od
        self.store = store
        self.requests = 0
        self.aborts = 0
        self.reset()

    def reset(self) -> None:
        """Drop any open transfer (an NMT reset)."""
        self._mode = ""            # "", "up" or "down"
        self._index, self._sub = 0, 0
        self._var: ODVariable | None = None
        self._buf = bytearray()
        self._size: int | None = None
        self._toggle = 0

    # -- the request -----------------------------------------------------------
    def on_request(self, data: bytes) -> bytes | None:
        """The reply to one request (8 bytes), or None (no reply is due)."""
        if len(data) != 8:
            return None
        self.requests += 1
        ccs = data[0] >> 5
        try:
            if ccs == 4:           # the client aborts: no reply
                self.reset()
                return None
            if ccs == 2:
                return self._init_upload(data)
            if ccs == 3:
                return self._upload_segment(data[0])
            if ccs == 1:
                return self._init_download(data)
            if ccs == 0:
                return self._download_segment(data)
            if ccs in (5, 6):
                self._index, self._sub = _HEAD.unpack_from(data)[1:]
            raise SdoAbortedError(COMMAND_SPECIFIER)
        except SdoAbortedError as exc:
            return self._abort(exc.code)
        except Exception:  # a store or codec bug must not stop the board: answer, go on
            return self._abort(GENERAL)

    def _abort(self, code: int) -> bytes:
        self.aborts += 1
        reply = _ABORT.pack(0x80, self._index, self._sub, code)
        self.reset()
        return reply

    def _find(self, data: bytes) -> ODVariable:
        self.reset()
        _, self._index, self._sub = _HEAD.unpack_from(data)
        if self._index not in self.od:
            raise SdoAbortedError(NO_OBJECT)
        obj = self.od[self._index]
        if isinstance(obj, ODVariable):
            if self._sub != 0:
                raise SdoAbortedError(NO_SUBINDEX)
            return obj
        if self._sub not in obj:
            raise SdoAbortedError(NO_SUBINDEX)
        return obj[self._sub]

    # -- upload ----------------------------------------------------------------
    def _init_upload(self, data: bytes) -> bytes:
        var = self._find(data)
        if not var.readable:
            raise SdoAbortedError(WRITE_ONLY)
        value = self.store.read(var)
        raw = var.encode_raw(var.default if value is None else value)
        head = _HEAD.pack(0, self._index, self._sub)[1:]
        if len(raw) <= 4:  # expedited, size indicated
            return bytes([0x43 | ((4 - len(raw)) << 2)]) + head + raw.ljust(4, b"\0")
        self._mode, self._buf, self._toggle = "up", bytearray(raw), 0
        return b"\x41" + head + struct.pack("<L", len(raw))

    def _upload_segment(self, cmd: int) -> bytes:
        if self._mode != "up":
            raise SdoAbortedError(COMMAND_SPECIFIER)
        if cmd & 0x10 != self._toggle:
            raise SdoAbortedError(TOGGLE_NOT_ALTERNATED)
        chunk, self._buf = self._buf[:7], self._buf[7:]
        last = not self._buf
        reply = bytes([self._toggle | ((7 - len(chunk)) << 1) | int(last)]) + chunk.ljust(7, b"\0")
        self._toggle ^= 0x10
        if last:
            self.reset()
        return reply

    # -- download --------------------------------------------------------------
    def _init_download(self, data: bytes) -> bytes:
        var = self._find(data)
        if not var.writable:
            raise SdoAbortedError(READ_ONLY)
        cmd = data[0]
        size = None
        if cmd & 0x02:     # expedited
            if cmd & 0x01:
                size = 4 - ((cmd >> 2) & 0x3)
            elif var.data_type in NUMBER_TYPES:
                size = len(var) // 8  # size not indicated: the type's
            else:
                size = 4
            self._commit(var, data[4:4 + size])
            return _HEAD.pack(0x60, self._index, self._sub) + b"\0" * 4
        if cmd & 0x01:
            size = struct.unpack_from("<L", data, 4)[0]
            self._check_length(var, size)
        self._mode, self._var, self._size, self._toggle = "down", var, size, 0
        return _HEAD.pack(0x60, self._index, self._sub) + b"\0" * 4

    def _download_segment(self, data: bytes) -> bytes:
        if self._mode != "down" or self._var is None:
            raise SdoAbortedError(COMMAND_SPECIFIER)
        cmd = data[0]
        if cmd & 0x10 != self._toggle:
            raise SdoAbortedError(TOGGLE_NOT_ALTERNATED)
        self._buf += data[1:8 - ((cmd >> 1) & 0x7)]
        if len(self._buf) > max(self._size or 0, 1 << 12):
            raise SdoAbortedError(LENGTH)
        reply = bytes([0x20 | self._toggle]) + b"\0" * 7
        self._toggle ^= 0x10
        if cmd & 0x01:      # the last segment
            if self._size is not None and len(self._buf) != self._size:
                raise SdoAbortedError(LENGTH)
            var, raw = self._var, bytes(self._buf)
            self._commit(var, raw)
            self.reset()
        return reply

    @staticmethod
    def _check_length(var: ODVariable, size: int) -> None:
        if var.data_type in NUMBER_TYPES and size != len(var) // 8:
            raise SdoAbortedError(LENGTH)

    def _commit(self, var: ODVariable, raw: bytes) -> None:
        self._check_length(var, len(raw))
        value = var.decode_raw(raw)
        if var.data_type in NUMBER_TYPES:
            if (var.min is not None and value < var.min) or (var.max is not None and value > var.max):
                raise SdoAbortedError(VALUE_RANGE)
        self.store.write(var, value)
