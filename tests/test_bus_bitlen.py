"""Frame lengths against values worked out by hand from ISO 11898-1.

The reference here builds each frame's bit string field by field, divides
by the CRC-15 polynomial with plain integer long division and inserts stuff
bits literally: a different method from rig.bus.bitlen's, so a shared
mistake is unlikely.  Fixed constants from the literature are checked too.
"""

from __future__ import annotations

import pytest

from rig.bus.bitlen import FrameBits, count_stuff_bits, frame_bits, worst_case_bits

TRAILER = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot, ACK delimiter, EOF, intermission


def crc15_long_division(bits: str) -> int:
    """Remainder of bits * x^15 divided by x^15+x^14+x^10+x^8+x^7+x^4+x^3+1."""
    poly = 0xC599  # with the x^15 term
    value = int(bits + "0" * 15, 2) if bits else 0
    for shift in range(len(bits) - 1, -1, -1):
        if value >> (shift + 15) & 1:
            value ^= poly << shift
    return value


def stuffed(bits: str) -> str:
    """The bit string with the transmitter's stuff bits inserted."""
    out, run = [], ""
    for b in bits:
        out.append(b)
        run = run + b if run.endswith(b) else b
        if len(run) == 5:
            s = "1" if b == "0" else "0"
            out.append(s)
            run = s
    return "".join(out)


def classic_reference(ident: int, data: bytes, extended: bool = False, remote: bool = False,
                      dlc: int | None = None) -> int:
    dlc = len(data) if dlc is None else dlc
    rtr = "1" if remote else "0"
    if extended:
        head = "0" + f"{ident >> 18:011b}" + "11" + f"{ident & 0x3FFFF:018b}" + rtr + "00"
    else:
        head = "0" + f"{ident:011b}" + rtr + "0" + "0"
    body = head + f"{dlc:04b}" + ("" if remote else "".join(f"{b:08b}" for b in data))
    body += f"{crc15_long_division(body):015b}"
    return len(stuffed(body)) + TRAILER


@pytest.mark.parametrize("ident,data,extended,remote,dlc,expected", [
    # all 34 bits SOF..CRC are 0 (CRC of zeros is 0): a stuff bit after every 5 -> 6
    (0x000, b"", False, False, None, 34 + 6 + TRAILER),
    # 0x555 alternates; DLC 8 of 0x55 bytes: no run of 5 in the header or data
    (0x555, b"\x55" * 8, False, False, None, None),
    (0x7FF, b"\xff" * 8, False, False, None, None),       # heavy stuffing of ones
    (0x123, bytes(range(1, 9)), False, False, None, None),
    (0x555, b"", False, True, 8, None),                   # remote frame asking for 8 bytes
    (0x1555_5555, b"\xaa" * 4, True, False, None, None),  # extended
    (0x0000_0000, b"", True, False, None, None),
    (0x1FFF_FFFF, b"", True, True, 2, None),              # extended remote
])
def test_classic_frames_match_the_hand_built_bit_string(ident, data, extended, remote, dlc,
                                                        expected):
    got = frame_bits(ident, data, extended=extended, remote=remote, dlc=dlc)
    assert got.nominal == classic_reference(ident, data, extended, remote, dlc)
    assert got.data == 0
    if expected is not None:
        assert got.total == expected


def test_reference_crc_matches_a_bitwise_shift_register():
    # the ISO 11898-1 shift-register description, bit by bit
    def shift_register(bits: str) -> int:
        crc = 0
        for b in bits:
            nxt = int(b) ^ (crc >> 14 & 1)
            crc = (crc << 1) & 0x7FFF
            if nxt:
                crc ^= 0x4599
        return crc
    for bits in ("1", "0101100111", "1" * 40, "0110" * 20):
        assert crc15_long_division(bits) == shift_register(bits)


def test_a_frame_without_stuffing():
    # 0x555 + DLC 8 + 0x55 data has no run of five before the CRC
    bits = "0" + "10101010101" + "000" + "1000" + "01010101" * 8
    assert count_stuff_bits(bits) == 0
    crc = f"{crc15_long_division(bits):015b}"
    n_stuff = len(stuffed(bits + crc)) - len(bits + crc)
    assert frame_bits(0x555, b"\x55" * 8).stuff == n_stuff
    assert frame_bits(0x555, b"\x55" * 8).total == 19 + 64 + 15 + n_stuff + TRAILER


@pytest.mark.parametrize("n,extended,expected", [
    (8, False, 135), (0, False, 55), (8, True, 160), (0, True, 80), (4, False, 95),
])
def test_worst_case_classic_matches_the_literature(n, extended, expected):
    # Davis et al. 2007: 8n + 47 + floor((34 + 8n - 1)/4) (standard), 67/54 extended
    assert worst_case_bits(n, extended=extended).total == expected


def test_worst_case_bounds_every_actual_frame():
    for ident in (0x000, 0x0F0, 0x3C3, 0x7FF):
        for data in (b"", b"\x00" * 8, b"\xff" * 8, b"\x0f\xf0" * 4, bytes(range(8))):
            assert frame_bits(ident, data).total <= worst_case_bits(len(data)).total


@pytest.mark.parametrize("brs", [False, True])
def test_fd_frame_without_stuffing(brs):
    # header: SOF, ID 0x555, RRS 0, IDE 0, FDF 1, res 0, BRS, ESI 0, DLC 1000 (8 bytes)
    # then 64 data bits of 0x55: no run of five; CRC-17 field: stuff count 4 bits,
    # CRC 17, 6 fixed stuff bits; then the 13-bit trailer at the arbitration rate
    got = frame_bits(0x555, b"\x55" * 8, fd=True, brs=brs)
    assert got.stuff == 0
    assert got.total == 22 + 64 + 4 + 17 + 6 + TRAILER  # 126
    if brs:
        # SOF..BRS (17 bits) and CRC delimiter..intermission at the nominal rate
        assert (got.nominal, got.data) == (17 + TRAILER, 5 + 64 + 27)
        assert got.duration_s(1_000_000, 5_000_000) == pytest.approx(30e-6 + 96 / 5e6)
    else:
        assert (got.nominal, got.data) == (126, 0)


def test_fd_long_payload_uses_crc21_and_pads_to_the_next_length():
    got = frame_bits(0x555, b"\x55" * 20, fd=True)  # padded to 20: already an FD length
    assert got.total == 22 + 160 + 4 + 21 + 7 + TRAILER
    padded = frame_bits(0x555, b"\x55" * 17, fd=True)  # 17 -> 20 bytes with zero padding
    assert padded.total >= 22 + 160 + 4 + 21 + 7 + TRAILER


def test_duration_splits_the_rates():
    assert FrameBits(nominal=30, data=96).duration_s(1e6, 5e6) == pytest.approx(49.2e-6)
    assert FrameBits(nominal=111).duration_s(500_000) == pytest.approx(222e-6)
