"""A campaign file (TOML) and the runs it stands for.

```toml
[campaign]
name = "electrostatic-study"
runs = 200            # runs per case; run i of every case has seed seed + i
seed = 0
duration = 20.0       # model time per run (default: the scenario's)
keep_recordings = false   # passing runs' MCAP too (failing runs always keep theirs)

[defaults]            # merged into every [[case]] (a case's keys win; tables merge)
device = "electrostatic"
controller = "blf-of"  # a built-in law, or "package.module:Class"
gains = {}             # tuned gains: the law's keyword options
scenario = "noise0.01"
device_options = {noise = true, noise_level = 0.01}
spread = {preset = "fabrication", fraction = 0.3}   # the board's own seeded spread
parameters = {k = {dist = "normal", std = 0.05}}    # relative: value = nominal * (1 + draw)
faults = [{kind = "drop", rate = 0.01}]             # rig.faults.specs / sensor fault specs
detect = ["ctl.sensor_lost", "fw.e2e_lost"]         # counters that count a detection

[[case]]
name = "noise 0.01"

[[criterion]]          # every run passes all of them (a case may add its own)
metric = "margin"
min = 0.0
```

Each run is a :class:`RunSpec`: plain data, the same in every process and on every
machine, so a run is a pure function of it (``rig.sim.campaigns.execute.run_one``).
"""

from __future__ import annotations

import hashlib
import json
import math
import random
import tomllib
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Mapping

from rig import registry
from rig.errors import ConfigError

CASE_KEYS = {"name", "device", "controller", "gains", "scenario", "device_options", "spread",
             "parameters", "faults", "detect", "criteria"}
CRITERION_OPS = ("min", "max", "equals")
DISTRIBUTIONS = ("uniform", "normal")
SPREAD_PRESETS = ("fabrication",)


@dataclass(frozen=True)
class Criterion:
    """``metric`` at least ``min``, at most ``max``, or equal to ``equals``."""

    metric: str
    op: str
    value: float | bool

    def holds(self, row: Mapping[str, Any]) -> bool:
        v = row.get(self.metric)
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return False  # an index that could not be computed is not a pass
        if self.op == "min":
            return v >= self.value
        if self.op == "max":
            return v <= self.value
        return v == self.value

    @property
    def text(self) -> str:
        sym = {"min": ">=", "max": "<=", "equals": "=="}[self.op]
        return f"{self.metric} {sym} {json.dumps(self.value)}"


@dataclass(frozen=True)
class Distribution:
    """A relative deviation: the parameter is ``nominal * (1 + draw)``."""

    kind: str
    a: float  # uniform: low; normal: mean
    b: float  # uniform: high; normal: standard deviation

    def draw(self, rng: random.Random) -> float:
        return rng.uniform(self.a, self.b) if self.kind == "uniform" else rng.gauss(self.a, self.b)


@dataclass(frozen=True)
class CaseSpec:
    name: str
    device: str
    controller: str
    scenario: str
    gains: tuple[tuple[str, Any], ...] = ()
    device_options: tuple[tuple[str, Any], ...] = ()
    parameters: tuple[tuple[str, Distribution], ...] = ()
    faults: tuple[tuple[tuple[str, Any], ...], ...] = ()  # each fault as sorted items
    detect: tuple[str, ...] = ()
    criteria: tuple[Criterion, ...] = ()


@dataclass(frozen=True)
class RunSpec:
    """One run: everything it needs, drawn already (picklable, the same everywhere)."""

    run: int
    case: str
    seed: int
    device: str
    controller: str
    scenario: str
    duration: float | None
    gains: tuple[tuple[str, Any], ...]
    device_options: tuple[tuple[str, Any], ...]
    params: tuple[tuple[str, float], ...]   # relative factors nominal -> this unit
    faults: tuple[tuple[tuple[str, Any], ...], ...]
    detect: tuple[str, ...]
    criteria: tuple[Criterion, ...]
    record: bool = False  # keep the MCAP even if it passes


@dataclass(frozen=True)
class Campaign:
    name: str
    runs: int
    seed: int
    duration: float | None
    keep_recordings: bool
    cases: tuple[CaseSpec, ...]
    source: str = ""  # the file's text, for the journal's identity check
    path: str = ""

    @property
    def total(self) -> int:
        return self.runs * len(self.cases)

    @property
    def digest(self) -> str:
        return hashlib.sha256(json.dumps(
            [asdict(c) for c in self.cases] + [self.runs, self.seed, self.duration],
            default=str, sort_keys=True).encode()).hexdigest()[:16]

    def run_specs(self) -> list[RunSpec]:
        return [self.run_spec(i) for i in range(self.total)]

    def run_spec(self, run: int) -> RunSpec:
        if not 0 <= run < self.total:
            raise ConfigError(f"run {run} not in this campaign (0..{self.total - 1})")
        case = self.cases[run // self.runs]
        i = run % self.runs
        seed = self.seed + i
        # its own stream per (campaign seed, case, run): str seeds hash the same in every process
        rng = random.Random(f"hilrig-campaign/{self.seed}/{case.name}/{i}")
        params = tuple((name, 1.0 + d.draw(rng)) for name, d in case.parameters)
        for name, factor in params:
            if not factor > 0:
                raise ConfigError(f"case {case.name!r} run {run}: parameter {name} drawn "
                                  f"factor {factor:.3g} <= 0; narrow its distribution")
        return RunSpec(run, case.name, seed, case.device, case.controller, case.scenario,
                       self.duration, case.gains, case.device_options, params, case.faults,
                       case.detect, case.criteria, self.keep_recordings)


def _criterion(t: Mapping[str, Any], where: str) -> Criterion:
    if not isinstance(t, Mapping) or "metric" not in t:
        raise ConfigError(f"{where}: a criterion is a table with metric and one of "
                          f"{', '.join(CRITERION_OPS)}")
    ops = [k for k in CRITERION_OPS if k in t]
    extra = set(t) - {"metric", *CRITERION_OPS}
    if len(ops) != 1 or extra:
        raise ConfigError(f"{where}: criterion on {t['metric']!r} needs exactly one of "
                          f"{', '.join(CRITERION_OPS)} (and nothing else)")
    value = t[ops[0]]
    if not isinstance(value, (int, float, bool)):
        raise ConfigError(f"{where}: criterion {t['metric']}: {ops[0]} must be a number or boolean")
    return Criterion(str(t["metric"]), ops[0], value if isinstance(value, bool) else float(value))


def _distribution(name: str, t: Any, where: str) -> Distribution:
    if not isinstance(t, Mapping):
        raise ConfigError(f"{where}: parameter {name} needs a table {{dist = ..., ...}}")
    kind = t.get("dist", "uniform")
    if kind == "uniform":
        keys, a, b = {"dist", "low", "high"}, t.get("low"), t.get("high")
    elif kind == "normal":
        keys, a, b = {"dist", "mean", "std"}, t.get("mean", 0.0), t.get("std")
    else:
        raise ConfigError(f"{where}: parameter {name}: dist {kind!r}, choose one of "
                          f"{', '.join(DISTRIBUTIONS)}")
    if set(t) - keys or not isinstance(a, (int, float)) or not isinstance(b, (int, float)):
        raise ConfigError(f"{where}: parameter {name}: {kind} takes {', '.join(sorted(keys - {'dist'}))} "
                          "(relative deviations, numbers)")
    if (kind == "uniform" and not a <= b) or (kind == "normal" and not b >= 0):
        raise ConfigError(f"{where}: parameter {name}: need low <= high / std >= 0")
    return Distribution(kind, float(a), float(b))


def _params_class(device: str) -> type:
    return type(registry.make_device(device).params)


def _case(t: Mapping[str, Any], index: int) -> CaseSpec:
    where = f"case {index} ({t.get('name', 'unnamed')})"
    unknown = set(t) - CASE_KEYS
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}; "
                          f"known: {', '.join(sorted(CASE_KEYS))}")
    device = t.get("device")
    if device not in registry.DEVICES:
        raise ConfigError(f"{where}: device {device!r}: choose one of {', '.join(registry.DEVICES)}")
    controller = str(t.get("controller") or registry.controller_module(device).DEFAULT_LAW)
    law = None if ":" in controller else controller
    _, scenario = registry.resolve(device, law, t.get("scenario"))
    options = dict(t.get("device_options", {}))
    spread = t.get("spread")
    if spread is not None:
        if not isinstance(spread, Mapping) or spread.get("preset") not in SPREAD_PRESETS \
                or set(spread) - {"preset", "fraction"}:
            raise ConfigError(f"{where}: spread = {{preset = \"fabrication\", fraction = F}}")
        options["spread"] = float(spread.get("fraction", 0.1))
    registry.make_device(device, scenario, options=options)  # unknown options fail here, not in a worker
    known = {f for f in _params_class(device).__dataclass_fields__}
    params = []
    for name, d in dict(t.get("parameters", {})).items():
        if name not in known:
            raise ConfigError(f"{where}: {device} has no parameter {name!r}; known: {', '.join(sorted(known))}")
        params.append((name, _distribution(name, d, where)))
    if params and "spread" in options:
        raise ConfigError(f"{where}: give either a spread preset or per-parameter distributions")
    faults = t.get("faults", [])
    if not isinstance(faults, list) or not all(isinstance(f, Mapping) for f in faults):
        raise ConfigError(f"{where}: faults is a list of tables (the [[fault]] keys)")
    from rig.sim.campaigns.execute import build_faults
    fault_items = tuple(tuple(sorted(f.items())) for f in faults)
    build_faults(device, fault_items)  # a bad spec fails at load time
    detect = tuple(str(x) for x in t.get("detect", ()))
    for name in detect:
        if name.partition(".")[0] not in ("fw", "ctl", "emcy", "rec"):
            raise ConfigError(f"{where}: detect counter {name!r}: fw.<field>, ctl.<field>, emcy.<code> or rec.babble")
    criteria = tuple(_criterion(c, where) for c in t.get("criteria", []))
    return CaseSpec(str(t.get("name", f"case{index}")), device, controller, scenario,
                    tuple(sorted(dict(t.get("gains", {})).items())), tuple(sorted(options.items())),
                    tuple(params), fault_items, detect, criteria)


def _merge(defaults: Mapping[str, Any], case: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(defaults)
    for key, value in case.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = {**out[key], **value}
        else:
            out[key] = value
    return out


def parse_campaign(text: str, path: str = "<campaign>") -> Campaign:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"campaign file {path} is not valid TOML: {exc}") from exc
    unknown = set(doc) - {"campaign", "defaults", "case", "criterion"}
    if unknown:
        raise ConfigError(f"campaign file {path}: unknown section(s) {', '.join(sorted(unknown))}; "
                          "known: [campaign], [defaults], [[case]], [[criterion]]")
    head = doc.get("campaign", {})
    bad = set(head) - {"name", "runs", "seed", "duration", "keep_recordings"}
    if bad:
        raise ConfigError(f"campaign file {path}: unknown [campaign] key(s) {', '.join(sorted(bad))}")
    runs, seed = head.get("runs", 1), head.get("seed", 0)
    if not isinstance(runs, int) or runs < 1 or not isinstance(seed, int):
        raise ConfigError(f"campaign file {path}: runs (>= 1) and seed are integers")
    duration = head.get("duration")
    if duration is not None and not (isinstance(duration, (int, float)) and duration > 0):
        raise ConfigError(f"campaign file {path}: duration is a positive model time")
    defaults = doc.get("defaults", {})
    tables = doc.get("case") or [{}]
    common = [_criterion(c, "[[criterion]]") for c in doc.get("criterion", [])]
    cases = []
    for i, t in enumerate(tables):
        c = _case(_merge(defaults, t), i)
        cases.append(replace(c, criteria=tuple(common) + c.criteria))
    names = [c.name for c in cases]
    if len(set(names)) != len(names):
        raise ConfigError(f"campaign file {path}: case names must be unique")
    return Campaign(str(head.get("name", Path(path).stem)), runs, seed,
                    None if duration is None else float(duration), bool(head.get("keep_recordings", False)),
                    tuple(cases), text, str(path))


def load_campaign(path: Path) -> Campaign:
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read campaign file {path}: {exc.strerror}") from exc
    return parse_campaign(text, str(path))


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a proportion k / n (95 % by default)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)

