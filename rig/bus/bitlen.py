"""Frame lengths on the wire, per ISO 11898-1 (classic CAN and CAN FD).

Lengths count every bit a frame holds the bus for: SOF through EOF plus the
3-bit interframe space, with bit stuffing counted on the frame's actual bits
(the CRC included) or, for budgets, at its worst case.

For CAN FD the bits before the BRS bit and from the CRC delimiter on run at
the arbitration bitrate, the rest at the data bitrate when BRS is set; the
switch is modelled at bit boundaries.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Sequence

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_TRAILER = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot, ACK delimiter, EOF, IFS


@dataclass(frozen=True)
class FrameBits:
    """A frame's length: bits at the arbitration rate and at the data rate."""

    nominal: int
    data: int = 0
    stuff: int = 0

    @property
    def total(self) -> int:
        return self.nominal + self.data

    def duration_s(self, bitrate: float, data_bitrate: float | None = None) -> float:
        """Seconds the frame holds the bus."""
        return self.nominal / bitrate + self.data / (data_bitrate or bitrate)


def fd_dlc_length(n: int) -> int:
    """The smallest CAN FD payload length that holds ``n`` bytes."""
    for length in FD_LENGTHS:
        if length >= n:
            return length
    raise ValueError(f"CAN FD payload of {n} bytes exceeds 64")


def _bits(value: int, width: int) -> str:
    return format(value, f"0{width}b")


def _crc_table(poly: int, width: int) -> tuple[int, ...]:
    mask = (1 << width) - 1
    top = 1 << (width - 1)
    table = []
    for byte in range(256):
        crc = byte << (width - 8)
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & mask if crc & top else (crc << 1) & mask
        table.append(crc)
    return tuple(table)


_CRC15_TABLE = _crc_table(0x4599, 15)


def _crc15(bits: str) -> int:
    """CAN CRC-15 of a bit string (init 0), byte-wise from a table.

    Leading zeros leave a zero-initialised CRC unchanged, so the string is
    left-padded to whole bytes.
    """
    n = -len(bits) % 8
    crc = 0
    for byte in int(bits, 2).to_bytes((len(bits) + n) // 8, "big"):
        crc = ((crc << 8) & 0x7FFF) ^ _CRC15_TABLE[((crc >> 7) ^ byte) & 0xFF]
    return crc


# runs shorter than 4 cannot reach 5 even with a carried stuff bit
_LONG_RUN = re.compile("0{4,}|1{4,}")


def count_stuff_bits(bits: Sequence[int] | str, upto: int | None = None) -> int:
    """Stuff bits a transmitter inserts into ``bits`` (after five equal bits).

    With ``upto``, only those inserted while sending the first ``upto`` bits.
    A stuff bit is the complement of the run it ends, so it counts as the
    first bit of the next run when a run's length (with such a carried bit)
    is a multiple of five.
    """
    s = bits if isinstance(bits, str) else "".join("1" if b else "0" for b in bits)
    if upto is not None:
        s = s[:upto]
    stuffed = 0
    carry_end = -1  # where a run ended with a stuff bit
    for m in _LONG_RUN.finditer(s):
        start, end = m.span()
        k, r = divmod(end - start + (start == carry_end), 5)
        if k:
            stuffed += k
            carry_end = -1 if r else end
    return stuffed


def _dlc_code(n: int) -> int:
    return n if n <= 8 else FD_LENGTHS.index(n)


def _header(arbitration_id: int, extended: bool, remote: bool, fd: bool, brs: bool,
            dlc: int) -> str:
    rtr = "0" if fd or not remote else "1"  # FD has RRS (always dominant) in its place
    if extended:
        bits = "0" + _bits(arbitration_id >> 18, 11) + "11" + _bits(arbitration_id & 0x3FFFF, 18)
        bits += rtr + ("10" + str(int(brs)) + "0" if fd else "00")  # FDF res BRS ESI / r1 r0
    else:
        bits = "0" + _bits(arbitration_id, 11) + rtr + "0"  # SOF ID RTR/RRS IDE
        bits += "10" + str(int(brs)) + "0" if fd else "0"  # FDF res BRS ESI / r0
    return bits + _bits(dlc, 4)


def frame_bits(arbitration_id: int, data: bytes = b"", *, extended: bool = False,
               remote: bool = False, fd: bool = False, brs: bool = False,
               dlc: int | None = None) -> FrameBits:
    """The exact length of one frame with its actual bits."""
    n = len(data)
    if fd:
        n = fd_dlc_length(n)
        data = bytes(data) + b"\x00" * (n - len(data))
        code = _dlc_code(n)
    else:
        code = n if dlc is None else dlc
        if remote:
            data = b""
    header = _header(arbitration_id, extended, remote, fd, brs, code)
    payload = _bits(int.from_bytes(data, "big"), 8 * len(data)) if data else ""
    if not fd:
        body = header + payload
        body += _bits(_crc15(body), 15)
        stuff = count_stuff_bits(body)
        return FrameBits(nominal=len(body) + stuff + _TRAILER, stuff=stuff)
    dynamic = header + payload
    stuff = count_stuff_bits(dynamic)
    crc_len = 17 if n <= 16 else 21
    tail = 4 + crc_len + (6 if crc_len == 17 else 7)  # stuff count, CRC, fixed stuff bits
    total = len(dynamic) + stuff + tail
    if not brs:
        return FrameBits(nominal=total + _TRAILER, stuff=stuff)
    arb = len(header) - 5  # SOF .. BRS; ESI and DLC follow at the data rate
    arb_bits = arb + count_stuff_bits(dynamic, upto=arb)
    return FrameBits(nominal=arb_bits + _TRAILER, data=total - arb_bits, stuff=stuff)


def worst_case_bits(n: int, *, extended: bool = False, fd: bool = False,
                    brs: bool = False) -> FrameBits:
    """The longest a frame of ``n`` data bytes can be (worst-case stuffing).

    Classic CAN: 47 + 8n + floor((34 + 8n - 1) / 4) bits for a standard ID
    (67 + 8n + floor((54 + 8n - 1) / 4) extended), IFS included.
    """
    if not fd:
        g = 54 if extended else 34
        stuffed = g + 8 * n
        stuff = (stuffed - 1) // 4
        return FrameBits(nominal=stuffed + stuff + _TRAILER, stuff=stuff)
    n = fd_dlc_length(n)
    header_len = 41 if extended else 22
    dynamic = header_len + 8 * n
    stuff = (dynamic - 1) // 4
    crc_len = 17 if n <= 16 else 21
    tail = 4 + crc_len + (6 if crc_len == 17 else 7)
    total = dynamic + stuff + tail
    if not brs:
        return FrameBits(nominal=total + _TRAILER, stuff=stuff)
    arb = header_len - 5
    arb_bits = arb + (arb - 1) // 4
    return FrameBits(nominal=arb_bits + _TRAILER, data=total - arb_bits, stuff=stuff)


def message_bits(msg: "can.Message") -> FrameBits:  # noqa: F821 - typing only
    """The exact length of a python-can message."""
    return frame_bits(msg.arbitration_id, bytes(msg.data), extended=msg.is_extended_id,
                      remote=msg.is_remote_frame, fd=msg.is_fd, brs=msg.bitrate_switch,
                      dlc=msg.dlc if msg.is_remote_frame else None)
