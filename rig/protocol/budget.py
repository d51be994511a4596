"""Bus budget: worst-case load of the devices' cyclic frames on one bus.

Each frame's length is its worst case (every possible stuff bit, 3-bit
interframe space included, see :mod:`rig.bus.bitlen`).  Rates come from the
DBC cycle times: frames with a 1 ms cycle (sensors, command) run at
``rate_hz``, the others at their own cycle (status, heartbeat: 100 ms);
on-demand frames (EMCY, NMT: cycle 0) are left out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from rig.bus.bitlen import FrameBits, fd_dlc_length, worst_case_bits
from rig.errors import ConfigError
from rig.protocol import DEVICES, load_protocol


@dataclass(frozen=True)
class BudgetRow:
    """One frame of the budget."""

    device: str
    name: str
    frame_id: int
    length: int           # payload bytes (the FD length it is sent in, for CAN FD)
    bits: FrameBits       # worst case
    rate_hz: float
    seconds: float        # bus time per frame

    @property
    def load(self) -> float:
        """This frame's share of the bus (fraction of time)."""
        return self.seconds * self.rate_hz


@dataclass(frozen=True)
class Budget:
    """Worst-case bus load of a set of frames at a bitrate."""

    rows: tuple[BudgetRow, ...]
    bitrate: int
    fd: bool
    data_bitrate: int | None

    @property
    def load(self) -> float:
        """Total worst-case load (fraction of bus time)."""
        return sum(r.load for r in self.rows)

    @property
    def frames_per_s(self) -> float:
        return sum(r.rate_hz for r in self.rows)

    def describe_bus(self) -> str:
        if not self.fd:
            return f"classic CAN {self.bitrate / 1e6:g} Mbit/s"
        if self.data_bitrate and self.data_bitrate != self.bitrate:
            return f"CAN FD {self.bitrate / 1e6:g}/{self.data_bitrate / 1e6:g} Mbit/s with BRS"
        return f"CAN FD {self.bitrate / 1e6:g} Mbit/s without BRS"

    def format(self) -> str:
        """A table per frame (bytes, worst-case bits, rate, load share) and the total."""
        head = f"{'device':<14}{'frame':<15}{'id':>6}{'bytes':>6}{'bits':>9}{'rate/Hz':>9}{'load':>9}"
        lines = [f"bus budget, worst-case stuffing, {self.describe_bus()}", head, "-" * len(head)]
        for r in self.rows:
            bits = f"{r.bits.total}" if not r.bits.data else f"{r.bits.nominal}+{r.bits.data}"
            lines.append(f"{r.device:<14}{r.name:<15}{r.frame_id:>#6x}{r.length:>6}{bits:>9}"
                         f"{r.rate_hz:>9g}{100 * r.load:>8.2f}%")
        lines.append("-" * len(head))
        lines.append(f"{'total':<29}{'':>6}{'':>6}{'':>9}{self.frames_per_s:>9g}"
                     f"{100 * self.load:>8.2f}%")
        return "\n".join(lines)


def bus_budget(bitrate: int = 1_000_000, fd: bool = False, data_bitrate: int | None = None,
               devices: Sequence[str] | None = None, rate_hz: float = 1000) -> Budget:
    """The worst-case load of ``devices`` (default: all three) on one bus.

    Args:
        bitrate: the (arbitration) bitrate in bit/s.
        fd: CAN FD frames; with ``data_bitrate`` (different from ``bitrate``) BRS is on.
        data_bitrate: the CAN FD data-phase bitrate.
        devices: which devices share the bus.
        rate_hz: the tick rate of the 1 ms cyclic frames (sensors, command).
    """
    if bitrate <= 0 or (data_bitrate is not None and data_bitrate <= 0) or rate_hz <= 0:
        raise ConfigError(f"bus budget: bitrate {bitrate}, data bitrate {data_bitrate} and "
                          f"rate {rate_hz} must be positive")
    if data_bitrate is not None and not fd:
        raise ConfigError("bus budget: a data bitrate needs fd=True")
    brs = fd and data_bitrate is not None and data_bitrate != bitrate
    rows = []
    for device in devices or DEVICES:
        for codec in load_protocol(device).codecs:
            if not codec.cycle_ms:
                continue
            rate = rate_hz if codec.cycle_ms == 1 else 1000.0 / codec.cycle_ms
            bits = worst_case_bits(codec.length, fd=fd, brs=brs)
            seconds = bits.duration_s(bitrate, data_bitrate if brs else None)
            length = fd_dlc_length(codec.length) if fd else codec.length
            rows.append(BudgetRow(device, codec.name, codec.frame_id, length, bits, rate, seconds))
    return Budget(tuple(rows), bitrate, fd, data_bitrate if brs else None)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rig.protocol.budget``: print the budget table."""
    import argparse

    parser = argparse.ArgumentParser(description="Worst-case bus load of the devices' frames.")
    parser.add_argument("--bitrate", type=int, default=1_000_000, help="(arbitration) bit/s")
    parser.add_argument("--fd", action="store_true", help="CAN FD frames")
    parser.add_argument("--data-bitrate", type=int, default=None, help="CAN FD data bit/s (BRS)")
    parser.add_argument("--rate", type=float, default=1000, help="tick rate of sensors/command, Hz")
    parser.add_argument("devices", nargs="*", help=f"default: {' '.join(DEVICES)}")
    args = parser.parse_args(argv)
    try:
        budget = bus_budget(args.bitrate, args.fd, args.data_bitrate, args.devices or None, args.rate)
    except ConfigError as exc:
        parser.error(str(exc))
    print(budget.format())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
