"""A campaign's results: the Parquet table, the summary, the plots."""

from __future__ import annotations

import math
import os
import shlex
from pathlib import Path
from typing import Any

from rig import registry
from rig.sim.campaigns.execute import build_faults
from rig.sim.campaigns.spec import Campaign, RunSpec, wilson

INPUTS = ("run", "case", "seed", "device", "controller", "scenario")
NOT_OUTCOMES = set(INPUTS) | {"passed", "failed", "recording", "emcy", "cpu_s"}


def columns(rows: list[dict[str, Any]]) -> list[str]:
    """Inputs, drawn parameters, then outputs, in first-seen order."""
    seen: dict[str, None] = {}
    for r in rows:
        seen.update(dict.fromkeys(r))
    keys = list(seen)
    params = [k for k in keys if k.startswith("param_")]
    rest = [k for k in keys if k not in INPUTS and k not in params]
    return [*INPUTS, *params, *rest]


def table(rows: list[dict[str, Any]]):
    """One row per run as a pyarrow Table; a parameter a run did not vary is its nominal (factor 1)."""
    import pyarrow as pa
    cols = columns(rows)
    data: dict[str, list] = {}
    for c in cols:
        fill: Any = 1.0 if c.startswith("param_") else (None if c in ("recording",) else math.nan)
        data[c] = [r.get(c, fill) for r in rows]
    return pa.table(data)


def write_table(rows: list[dict[str, Any]], path: Path) -> Path:
    import pyarrow.parquet as pq
    tmp = path.with_suffix(".tmp")
    pq.write_table(table(rows), tmp)
    os.replace(tmp, path)
    return path


def realtime_command(spec: RunSpec) -> str:
    """``rig run`` of the same device, law, scenario, seed and faults in real time, viewed live."""
    ticks = (spec.duration if spec.duration is not None
             else registry.scenarios(spec.device)[spec.scenario].duration) / registry.model_dt(spec.device)
    args = ["rig", "run", spec.device, "--controller", spec.controller, "--scenario", spec.scenario,
            "--seed", str(spec.seed), "--duration", f"{ticks * 1e-3:g}"]
    bus, sensor = build_faults(spec.device, spec.faults)
    for f in bus:
        opts = [f"ids={'+'.join(hex(i) for i in sorted(f.ids))}"] if f.ids else []
        opts.append(f"rate={f.rate:g}")
        if f.start:
            opts.append(f"start={f.start:g}")
        if math.isfinite(f.end):
            opts.append(f"end={f.end:g}")
        args += ["--fault", f"{f.kind.value}:" + ",".join(opts)]
    for s in sensor:
        opts = [f"signal={s.signal}", f"start={s.start:g}"] + ([f"end={s.end:g}"] if math.isfinite(s.end) else [])
        opts += [f"value={s.value:g}"] if s.value else []
        args += ["--fault", f"{s.kind.value}:" + ",".join(opts)]
    return shlex.join(args + ["--view"])


def _worst_key(campaign: Campaign):
    crit = next((c for case in campaign.cases for c in case.criteria if c.op in ("min", "max")), None)

    def key(r: dict[str, Any]) -> tuple:
        v = r.get(crit.metric, math.nan) if crit else math.nan
        v = math.inf if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)
        return (r["passed"], v if crit is None or crit.op == "min" else -v, r["run"])
    return key, crit


def summary(campaign: Campaign, rows: list[dict[str, Any]], out: Path, worst: int = 5) -> str:
    n = len(rows)
    k = sum(bool(r["passed"]) for r in rows)
    lo, hi = wilson(k, n)
    lines = [f"campaign {campaign.name}: {n} of {campaign.total} runs, {len(campaign.cases)} case(s)",
             f"passed {k} / {n} = {k / n:.1%} (95 % Wilson interval {lo:.1%} .. {hi:.1%})" if n else "no runs"]
    if len(campaign.cases) > 1:
        for case in campaign.cases:
            cr = [r for r in rows if r["case"] == case.name]
            if cr:
                ck = sum(bool(r["passed"]) for r in cr)
                lines.append(f"  {case.name}: {ck} / {len(cr)} passed")
    crits = sorted({c.text for case in campaign.cases for c in case.criteria})
    lines.append("criteria: " + ("; ".join(crits) if crits else "none"))
    key, crit = _worst_key(campaign)
    ranked = sorted(rows, key=key)[:worst]
    if ranked:
        lines.append(f"worst {len(ranked)} (failing first, then by {crit.metric if crit else 'run'}):")
    src = campaign.path or "CAMPAIGN.toml"
    for r in ranked:
        spec = campaign.run_spec(int(r["run"]))
        value = f", {crit.metric} = {r.get(crit.metric)!r}" if crit else ""
        lines.append(f"  run {r['run']} ({r['case']}, seed {r['seed']}){value}: "
                     + ("passed" if r["passed"] else f"FAILED {r['failed']}")
                     + (f", recording {out / r['recording']}" if r.get("recording") else ""))
        rerun = shlex.quote(str(out / f"rerun-{r['run']}"))
        lines.append(f"    lockstep, exact: rig campaign run {shlex.quote(src)} --only {r['run']} "
                     f"--keep-recordings --out {rerun}")
        lines.append(f"    real time:       {realtime_command(spec)}"
                     + ("  (drawn parameters: not applied by rig run)" if spec.params else ""))
    return "\n".join(lines)


def plots(campaign: Campaign, rows: list[dict[str, Any]], out: Path) -> list[Path]:
    """A histogram of every numeric outcome; each drawn parameter against the first criterion's metric."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    out.mkdir(parents=True, exist_ok=True)
    cols = columns(rows)
    numeric = [c for c in cols if c not in NOT_OUTCOMES and not c.startswith("param_")
               and all(isinstance(r.get(c), (int, float)) and not isinstance(r.get(c), bool)
                       for r in rows)]
    numeric = [c for c in numeric if np.isfinite([float(r[c]) for r in rows]).any()]
    paths = []
    if numeric:
        ncol = min(4, len(numeric))
        nrow = math.ceil(len(numeric) / ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(3.6 * ncol, 2.6 * nrow), squeeze=False)
        for ax, c in zip(axes.flat, numeric):
            v = np.array([float(r[c]) for r in rows])
            ax.hist(v[np.isfinite(v)], bins=30)
            ax.set_title(c, fontsize=9)
        for ax in list(axes.flat)[len(numeric):]:
            ax.set_visible(False)
        fig.suptitle(f"{campaign.name}: {len(rows)} runs", fontsize=10)
        fig.tight_layout()
        paths.append(out / "histograms.png")
        fig.savefig(paths[-1], dpi=100)
        plt.close(fig)
    _, crit = _worst_key(campaign)
    params = [c for c in cols if c.startswith("param_")]
    target = crit.metric if crit else (numeric[0] if numeric else None)
    if params and target:
        ncol = min(4, len(params))
        nrow = math.ceil(len(params) / ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(3.6 * ncol, 2.8 * nrow), squeeze=False)
        y = np.array([float(r.get(target, math.nan)) for r in rows])
        ok = np.array([bool(r["passed"]) for r in rows])
        for ax, c in zip(axes.flat, params):
            x = np.array([float(r.get(c, 1.0)) for r in rows])
            ax.scatter(x[ok], y[ok], s=6, label="passed")
            ax.scatter(x[~ok], y[~ok], s=10, c="red", label="failed")
            ax.set_xlabel(f"{c[6:]} / nominal", fontsize=8)
            ax.set_ylabel(target, fontsize=8)
        for ax in list(axes.flat)[len(params):]:
            ax.set_visible(False)
        axes.flat[0].legend(fontsize=7)
        fig.tight_layout()
        paths.append(out / "parameters.png")
        fig.savefig(paths[-1], dpi=100)
        plt.close(fig)
    return paths
