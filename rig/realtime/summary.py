"""The end-of-run summary table of ``rig run``."""

from __future__ import annotations

from typing import Any

from rig.realtime.conductor import BoardSettings, RunOutcome


def _get(d: Any, *keys: str, default: Any = None) -> Any:
    for key in keys:
        if not isinstance(d, dict) or key not in d:
            return default
        d = d[key]
    return d


def _fmt(value: Any, unit: str = "", digits: int = 4) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}g}{unit}"
    return f"{value}{unit}"


def board_rows(o: RunOutcome, board: BoardSettings, producer: dict) -> list[tuple[str, str]]:
    """One board's rows: its tracking, loop timing, round trip, counters (``producer``: the
    SYNC producer's report, shown among them; empty: not shown)."""
    s = o.settings
    dev, ctl = (o.reports.get(s.name(role, board), {}) for role in ("device", "controller"))
    rec = o.reports.get("recorder", {})
    rows: list[tuple[str, str]] = []
    indices = ctl.get("indices") or {}
    if indices:
        rows.append(("tracking", "  ".join(f"{k} {_fmt(v)}" for k, v in indices.items())))
    t = dev.get("timing") or {}
    if t:
        rows.append(("tick lateness", f"p50 {_fmt(t.get('late_p50_us'), ' us', 3)}  p99 "
                     f"{_fmt(t.get('late_p99_us'), ' us', 3)}  p99.9 {_fmt(t.get('late_p999_us'), ' us', 3)}  "
                     f"max {_fmt(t.get('late_max_us'), ' us', 3)}  ({t.get('ticks')} ticks)"))
        rows.append(("device work/tick", f"p50 {_fmt(t.get('work_p50_us'), ' us', 3)}  "
                     f"p99 {_fmt(t.get('work_p99_us'), ' us', 3)}"))
    sy = dev.get("sync") or {}
    if dev.get("cycle") == "sync" or sy.get("syncs"):
        rows.append(("cycle", f"{dev.get('cycle', '?')} (SYNCs seen by the board {sy.get('syncs', 0)})"))
        rows.append(("SYNC jitter", f"interval deviation from 1 ms p50 {_fmt(sy.get('deviation_p50_us'), ' us', 3)}  "
                     f"p99 {_fmt(sy.get('deviation_p99_us'), ' us', 3)}  "
                     f"max {_fmt(sy.get('deviation_max_us'), ' us', 3)}  (gaps >= 1.5 ms: {sy.get('gaps', 0)})"))
        rows.append(("device work/SYNC", f"p50 {_fmt(sy.get('work_p50_us'), ' us', 3)}  "
                     f"p99 {_fmt(sy.get('work_p99_us'), ' us', 3)}"))
    if producer:
        pt = producer.get("timing") or {}
        rows.append(("SYNC producer", f"rig sync: sent {producer.get('syncs_sent', 0)}, lateness p50 "
                     f"{_fmt(pt.get('late_p50_us'), ' us', 3)}  p99 {_fmt(pt.get('late_p99_us'), ' us', 3)}  "
                     f"max {_fmt(pt.get('late_max_us'), ' us', 3)}, sent a period late "
                     f"{producer.get('late_syncs', 0)}" + (f", periods skipped {producer['missed_periods']}"
                                                           if producer.get("missed_periods") else "")
                     + f", SYNCs of another producer "
                     f"{producer.get('foreign_syncs', 0)}"))
    elif ctl.get("sync_producer"):
        rows.append(("SYNC producer", f"the controller: sent {_get(ctl, 'counters', 'syncs_sent', default=0)}"))
    rt = next((r for r in rec.get("timing", ()) if r.get("device") == board.device), {})
    if rt:
        rows.append(("round trip", f"sensor->command on the bus p50 {_fmt(rt.get('round_trip_p50_us'), ' us', 3)}  "
                     f"p99 {_fmt(rt.get('round_trip_p99_us'), ' us', 3)}  "
                     f"max {_fmt(rt.get('round_trip_max_us'), ' us', 3)}"))
    if ctl.get("sdo_readback"):
        rows.append(("SDO configuration", "read back " + ", ".join(
            f"{k}={v}" for k, v in ctl["sdo_readback"].items())
            + (f"  FAILED: {ctl['config_error']}" if ctl.get("config_error") else "")))
    c = ctl.get("compute_us") or {}
    if c:
        rows.append(("controller compute", f"p50 {_fmt(c.get('p50'), ' us', 3)}  p99 {_fmt(c.get('p99'), ' us', 3)}"))
    dc = dev.get("counters") or {}
    if dc:
        ticks = max(int(t.get("ticks") or 0), 1)
        misses = dc.get("deadline_misses", 0)
        rows.append(("deadline misses", f"{misses} ({misses / ticks * 1e5:.0f} per 1e5 ticks)"))
        rows.append(("watchdog", f"trips {dc.get('watchdog_trips', 0)}, EMCY sent {dc.get('emcy_sent', 0)}"))
        rows.append(("E2E at device", f"command errors {dc.get('e2e_errors', 0)}, lost {dc.get('e2e_lost', 0)}, "
                     f"bad frames {dc.get('bad_frames', 0)}"))
    cc = ctl.get("counters") or {}
    if cc:
        rows.append(("E2E at controller", f"sensor ok {cc.get('sensor_ok', 0)}, lost {cc.get('sensor_lost', 0)}, "
                     f"repeated {cc.get('sensor_repeated', 0)}, CRC errors {cc.get('sensor_crc_errors', 0)}, "
                     f"heartbeat timeouts {cc.get('heartbeat_timeouts', 0)}"))
        if cc.get("sensor_skipped"):
            rows.append(("stale sensor frames", f"skipped {cc['sensor_skipped']} (no command for a sample "
                         f"older than {_fmt(ctl.get('max_age_us'), ' us', 3)} or superseded)"))
    return rows


def summary_rows(o: RunOutcome) -> list[tuple[str, str]]:
    s = o.settings
    rec = o.reports.get("recorder", {})
    producer = o.reports.get("sync") or {}
    if not s.multi:
        rows = board_rows(o, s.boards[0], producer)
    else:
        rows = []
        for board in s.boards:
            rows.append((f"[{board.device}]", f"controller {board.law}, scenario {board.scenario}"))
            rows += [(f"  {k}", v) for k, v in board_rows(o, board, {})]
        if producer:
            rows += [(k, v) for k, v in board_rows(o, s.boards[0], producer) if k == "SYNC producer"]
    b = o.bus_stats or {}
    if b:
        rows.append(("bus load", f"mean {_fmt(b.get('load_total'), '', 3)}  last {b.get('window_s', 1):g} s {_fmt(b.get('load_window'), '', 3)}  "
                     f"({b.get('timing', '?')} timing, {b.get('bitrate', '?')} bit/s)"))
    on_bus = b.get("frames")
    recorded = rec.get("frames_written")
    if on_bus is not None or recorded is not None:
        verdict = "" if on_bus is None or recorded is None else (
            "  (all recorded)" if on_bus == recorded else f"  ({on_bus - recorded} NOT recorded)"
            if on_bus > recorded else f"  (all recorded, and {recorded - on_bus} sent after the bus's count)")
        rows.append(("frames", f"on the bus {_fmt(on_bus)}, recorded {_fmt(recorded)}{verdict}"))
    rows += _process_rows(o)
    if o.host:
        rows.append(("host", "; ".join(o.host)))
    rows.append(("recording", str(s.path)))
    return rows


def _process_rows(o: RunOutcome) -> list[tuple[str, str]]:
    """The recorder's scheduling, every reader's receive overruns, each process's CPU."""
    rows: list[tuple[str, str]] = []
    rec = o.reports.get("recorder", {})
    if rec:
        rt = rec.get("realtime") or {}
        errors = (o.bus_stats or {}).get("errors") or {}
        by_pid = (o.bus_stats or {}).get("rx_overruns_by_pid") or {}
        names = {str(pid): name for name, pid in o.pids.items()}
        overruns = (f", rx overruns {errors.get('rx_overruns', 0)}"
                    + (" (" + ", ".join(f"{names.get(pid, 'pid ' + pid)} {n}" for pid, n in by_pid.items())
                       + ")" if by_pid else "")) if o.bus_stats else ""
        rows.append(("recorder", (f"SCHED_FIFO {rt['fifo_priority']}" if rt.get("fifo_priority")
                                  else "SCHED_OTHER") + overruns))
    if o.cpu:
        rows.append(("CPU, % of one core", f"total {sum(o.cpu.values()):.1f}: " + ", ".join(
            f"{name} {pct:.1f}" for name, pct in o.cpu.items())))
    return rows


def report_boards(o: RunOutcome) -> dict[str, dict]:
    """Per board, what ``rig run --report`` says of it: law, tracking, misses, round trip."""
    s = o.settings
    rec = o.reports.get("recorder", {})
    out: dict[str, dict] = {}
    for board in s.boards:
        dev, ctl = (o.reports.get(s.name(role, board), {}) for role in ("device", "controller"))
        ticks = int(_get(dev, "timing", "ticks", default=0) or 0)
        misses = _get(dev, "counters", "deadline_misses")
        rt = next((r for r in rec.get("timing", ()) if r.get("device") == board.device
                   and r.get("scope", "run") == "run"), {})
        out[board.device] = {
            "controller": board.law, "scenario": board.scenario, "indices": ctl.get("indices") or {},
            "ticks": ticks, "deadline_misses": misses,
            "misses_per_1e5": None if misses is None else misses / max(ticks, 1) * 1e5,
            "round_trip_us": {q: rt.get(f"round_trip_{q}_us") for q in ("p50", "p99", "max")},
            "device": s.name("device", board), "controller_process": s.name("controller", board)}
    return out


def format_summary(o: RunOutcome) -> str:
    s = o.settings
    what = (f"{s.device}, controller {s.law}, scenario {s.scenario}" if not s.multi else
            f"{len(s.boards)} boards on one bus ({', '.join(b.device for b in s.boards)})")
    head = f"hilrig run: {what}, {s.duration_s:g} s ({o.wall_s:.1f} s wall)"
    rows = summary_rows(o)
    width = max(len(k) for k, _ in rows)
    lines = [head, "-" * len(head)] + [f"{k:<{width}}  {v}" for k, v in rows]
    for n in o.notes:
        lines.append(f"note: {n}")
    for p in o.problems:
        lines.append(f"problem: {p}")
    return "\n".join(lines)
