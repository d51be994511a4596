"""Passive timing statistics: what a listener can tell from bus timestamps alone.

Per device: sensor-frame period and its jitter, the sensor-to-command round
trip (the first command after each sensor frame), E2E errors seen; bus-wide:
frames and bus load.  Bus load is given as two bounds, from frame lengths
without stuff bits and with worst-case stuffing: the exact stuffing of every
frame (``rig.bus.bitlen.message_bits``) costs ~35 us per frame, too much for
a recorder meant to keep up with a full bus.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Callable, Mapping

import numpy as np

from rig.bus.bitlen import frame_bits, worst_case_bits
from rig.metrics import StatsRing, percentiles_us


@lru_cache(maxsize=512)
def frame_bit_bounds(dlc_bytes: int, extended: bool, remote: bool, fd: bool,
                     brs: bool) -> tuple[int, int]:
    """(bits without stuffing, worst-case bits) of one frame at the nominal rate.

    With BRS the data-phase bits are scaled to the nominal rate by the caller.
    """
    exact = frame_bits(0, bytes(dlc_bytes), extended=extended, remote=remote, fd=fd, brs=brs,
                       dlc=dlc_bytes if remote else None)
    worst = worst_case_bits(0 if remote else dlc_bytes, extended=extended, fd=fd, brs=brs)
    return exact.total - exact.stuff, worst.total


def percentile_fields(values_ns: np.ndarray, prefix: str) -> dict[str, float]:
    """``<prefix>_p50_us``, ``_p99_us``, ``_max_us`` of ns values (empty: nothing)."""
    if len(values_ns) == 0:
        return {}
    p50, p99, pmax = percentiles_us(np.asarray(values_ns) / 1e3, (50, 99, 100))
    return {f"{prefix}_p50_us": p50, f"{prefix}_p99_us": p99, f"{prefix}_max_us": pmax}


SAMPLES = 1 << 16


@dataclass
class _Device:
    sensor_frames: int = 0
    command_frames: int = 0
    e2e_errors: int = 0
    lost_frames: int = 0
    last_sensor_ns: int | None = None
    awaiting_command: bool = False
    # bounded rings: a run's percentiles cover its last SAMPLES periods (65 s at 1 kHz), so a
    # recording of hours does not grow the recorder (the soak measured +37 MB in 10 min before)
    periods: StatsRing = field(default_factory=lambda: StatsRing(SAMPLES))
    round_trips: StatsRing = field(default_factory=lambda: StatsRing(SAMPLES))

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {"sensor_frames": self.sensor_frames,
                               "command_frames": self.command_frames,
                               "e2e_errors": self.e2e_errors, "lost_frames": self.lost_frames}
        out.update(percentile_fields(self.periods.values_ns(), "period"))
        if len(self.periods):
            p = self.periods.values_ns().astype(float)
            dev = np.abs(p - np.median(p)) / 1e3
            out["jitter_p99_us"] = float(np.percentile(dev, 99))
            out["jitter_max_us"] = float(dev.max())
        out.update(percentile_fields(self.round_trips.values_ns(), "round_trip"))
        return out


class _Acc:
    """What a window (or a run) counted: bus-wide, and per device."""

    __slots__ = ("frames", "bits", "bits_worst", "devices")

    def __init__(self, devices: list[str]) -> None:
        self.frames = 0
        self.bits = 0.0
        self.bits_worst = 0.0
        self.devices = {d: _Device() for d in devices}

    def fold(self, other: "_Acc") -> None:
        """Add ``other``'s counts and samples (a window closed into the run)."""
        self.frames += other.frames
        self.bits += other.bits
        self.bits_worst += other.bits_worst
        for name, d in self.devices.items():
            o = other.devices[name]
            d.sensor_frames += o.sensor_frames
            d.command_frames += o.command_frames
            d.e2e_errors += o.e2e_errors
            d.lost_frames += o.lost_frames
            d.periods.extend(o.periods.values_ns())
            d.round_trips.extend(o.round_trips.values_ns())


class PassiveTiming:
    """Accumulates statistics per window, and per run as the sum of its windows.

    Each frame is counted once, in the window open; a run's figures are its closed windows folded
    together, and the open one (the recorder's per-frame work is one count, not two).

    Args:
        sensor_ids: sensor frame ID -> device.
        command_ids: command frame ID -> device.
        bitrate: nominal bitrate in bit/s; ``data_bitrate`` for CAN FD BRS.
        e2e_check: ``(frame_id, data) -> ok`` for E2E-protected IDs, or ``None``.
    """

    def __init__(self, sensor_ids: Mapping[int, str], command_ids: Mapping[int, str], *,
                 bitrate: float = 1_000_000, data_bitrate: float | None = None,
                 e2e_check: Callable[[int, bytes], tuple[bool, int]] | None = None) -> None:
        self.sensor_ids = dict(sensor_ids)
        self.command_ids = dict(command_ids)
        self.bitrate = float(bitrate)
        self.data_ratio = float(bitrate) / float(data_bitrate or bitrate)
        self.e2e_check = e2e_check
        self._devices = sorted(set(self.sensor_ids.values()) | set(self.command_ids.values()))
        self._window = _Acc(self._devices)
        self._run = _Acc(self._devices)
        # frame ID -> (is a sensor frame, device): one lookup per frame
        self._roles = {**{i: (False, d) for i, d in self.command_ids.items()},
                       **{i: (True, d) for i, d in self.sensor_ids.items()}}
        self.window_start_ns: int | None = None
        self.run_start_ns: int | None = None
        self.last_ns: int | None = None

    def observe(self, t_ns: int, frame_id: int, data: bytes, *, dlc: int, extended: bool = False,
                remote: bool = False, fd: bool = False, brs: bool = False) -> None:
        """Account for one frame seen at bus time ``t_ns``."""
        if self.run_start_ns is None:
            self.run_start_ns = self.window_start_ns = t_ns
        self.last_ns = t_ns
        bits, worst = frame_bit_bounds(len(data) if not remote else dlc, extended, remote, fd, brs)
        if brs:  # data-phase bits take less time: count them at the nominal rate
            bits, worst = bits * self.data_ratio, worst * self.data_ratio
        acc = self._window
        acc.frames += 1
        acc.bits += bits
        acc.bits_worst += worst
        role = self._roles.get(frame_id)
        if role is None:
            return
        sensor, name = role
        d = acc.devices[name]
        if sensor:
            d.sensor_frames += 1
            if d.last_sensor_ns is not None:
                d.periods.add(t_ns - d.last_sensor_ns)
            d.last_sensor_ns = t_ns
            d.awaiting_command = True
        else:
            d.command_frames += 1
            if d.awaiting_command and d.last_sensor_ns is not None:
                d.round_trips.add(t_ns - d.last_sensor_ns)
            d.awaiting_command = False
        if self.e2e_check is not None:
            ok, lost = self.e2e_check(frame_id, data)
            d.e2e_errors += 0 if ok else 1
            d.lost_frames += lost

    def _rows(self, acc: _Acc, scope: str, start: int | None,
              end: int) -> list[dict[str, Any]]:
        start = end if start is None else start
        span = max(end - start, 1) / 1e9
        bus = {"scope": scope, "source": "recorder", "device": "", "window_start_ns": start,
               "window_end_ns": end, "frames": acc.frames,
               "bus_load": acc.bits / self.bitrate / span,
               "bus_load_worst": acc.bits_worst / self.bitrate / span}
        rows = [bus]
        for name, dev in acc.devices.items():
            rows.append({"scope": scope, "source": "recorder", "device": name,
                         "window_start_ns": start, "window_end_ns": end, **dev.stats()})
        return rows

    def window(self, end_ns: int) -> list[dict[str, Any]]:
        """Rows of the window ending at ``end_ns`` (one bus-wide, one per device); folds it into
        the run and opens the next."""
        closed = self._window
        rows = self._rows(closed, "window", self.window_start_ns, end_ns)
        self._run.fold(closed)
        self._window = _Acc(self._devices)
        for name, d in closed.devices.items():  # a round trip may span two windows
            self._window.devices[name].last_sensor_ns = d.last_sensor_ns
            self._window.devices[name].awaiting_command = d.awaiting_command
        self.window_start_ns = end_ns
        return rows

    def run(self, end_ns: int | None = None) -> list[dict[str, Any]]:
        """Rows of the whole run so far (the closed windows and the open one)."""
        end = end_ns if end_ns is not None else (self.last_ns or 0)
        acc = _Acc(self._devices)
        acc.fold(self._run)
        acc.fold(self._window)
        return self._rows(acc, "run", self.run_start_ns, end)
