"""Running a campaign: in this process, on a local process pool or on a Dask cluster.

Every finished run is appended to ``OUT/journal.jsonl`` (one JSON line, flushed and
synced) after its recording, if any, is on disk; a restart reads the journal and
runs only what is missing, so an interrupted campaign (Ctrl-C, kill -9, a lost
machine) resumes where it stopped.  The journal's rows, sorted by run, are the
results table whatever order the runs finished in.
"""

from __future__ import annotations

import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from rig.sim.campaigns.execute import run_one
from rig.sim.campaigns.spec import Campaign, RunSpec
from rig.errors import ConfigError

JOURNAL = "journal.jsonl"
META = "campaign.json"


@dataclass
class Outcome:
    rows: list[dict[str, Any]]   # every run's row, by run
    ran: int                     # runs done in this call (the rest came from the journal)
    wall_s: float                # wall time of this call's runs


def read_journal(path: Path) -> dict[int, dict[str, Any]]:
    """The rows written so far; a line cut short by a kill is dropped (and cut off the file)."""
    done: dict[int, dict[str, Any]] = {}
    if not path.exists():
        return done
    raw = path.read_bytes()
    good = raw.rfind(b"\n") + 1
    if good < len(raw):
        with open(path, "r+b") as f:
            f.truncate(good)
    for line in raw[:good].splitlines():
        row = json.loads(line)
        done[int(row["run"])] = row
    return done


def _check_out(campaign: Campaign, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    meta = out / META
    mine = {"name": campaign.name, "digest": campaign.digest, "runs": campaign.total}
    if meta.exists():
        theirs = json.loads(meta.read_text())
        if theirs.get("digest") != campaign.digest:
            raise ConfigError(f"{out} holds the results of another campaign ({theirs.get('name')}, "
                              f"{theirs.get('digest')}); choose another --out or delete it")
    else:
        tmp = meta.with_suffix(".tmp")
        tmp.write_text(json.dumps(mine, indent=1) + "\n")
        os.replace(tmp, meta)


def _results_local(todo: list[RunSpec], workers: int) -> Iterator[dict[str, Any]]:
    if workers == 1 or len(todo) <= 1:
        for spec in todo:
            yield run_one(spec)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(run_one, spec) for spec in todo]
        try:
            for fut in as_completed(futures):
                yield fut.result()
        finally:
            for fut in futures:
                fut.cancel()


def _results_dask(todo: list[RunSpec], address: str) -> Iterator[dict[str, Any]]:
    try:
        from distributed import Client, as_completed as dask_completed
    except ImportError as exc:
        raise ConfigError("--scheduler needs Dask: pip install 'hilrig[dask]'") from exc
    with Client(address, set_as_default=False, timeout="30s") as client:
        futures = client.map(run_one, todo, pure=False)
        try:
            for fut in dask_completed(futures, loop=client.loop):
                yield fut.result()
        finally:
            client.cancel(futures)


def run(campaign: Campaign, out: Path, *, workers: int | None = None, scheduler: str | None = None,
        only: list[int] | None = None, keep_recordings: bool = False, progress: bool | None = None
        ) -> Outcome:
    """Run what the journal in ``out`` lacks; return every row (journal + new), by run."""
    _check_out(campaign, out)
    journal = out / JOURNAL
    done = read_journal(journal)
    runs = range(campaign.total) if only is None else only
    todo = [campaign.run_spec(i) for i in runs if i not in done]
    if keep_recordings:
        from dataclasses import replace
        todo = [replace(s, record=True) for s in todo]
    workers = workers or os.cpu_count() or 1
    show = sys.stderr.isatty() if progress is None else progress
    from tqdm import tqdm
    bar = tqdm(total=len(runs), initial=len(runs) - len(todo), unit="run", desc=campaign.name,
               disable=not show, smoothing=0.1)
    results = _results_dask(todo, scheduler) if scheduler else _results_local(todo, workers)
    t0 = time.perf_counter()
    ran = 0
    with open(journal, "a") as j:
        for res in results:
            row = res["row"]
            if "mcap" in res:
                rec = out / "recordings" / f"run-{row['run']:05d}.mcap"
                rec.parent.mkdir(exist_ok=True)
                tmp = rec.with_suffix(".tmp")
                tmp.write_bytes(res["mcap"])
                os.replace(tmp, rec)
                row["recording"] = str(rec.relative_to(out))
            j.write(json.dumps(row) + "\n")
            j.flush()
            os.fsync(j.fileno())
            done[int(row["run"])] = row
            ran += 1
            bar.update(1)
            if not row["passed"]:
                bar.set_postfix_str(f"{sum(not r['passed'] for r in done.values())} failed")
    bar.close()
    wall = time.perf_counter() - t0
    return Outcome([done[i] for i in sorted(done) if only is None or i in set(only)], ran, wall)
