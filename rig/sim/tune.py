"""``rig tune``: one tuning procedure for every law of a comparison.

Same for every contestant, so a comparison of tuned laws is fair:

- **task**: the device's ``TUNE_SCENARIO`` (servo valve: ``train``, 55 + 7.5 sin(2 pi t) mm with
  seal friction and LVDT noise); none of the tasks the laws are then compared on;
- **cost** (:func:`cost`): the RMS of the *true* tracking error after the scenario's skip
  (servo valve: true piston position minus reference, m); a run that trips the board's
  fail-safe or yields a non-finite error costs :data:`FAILED_COST`;
- **budget**: a number of closed-loop evaluations, each a full lockstep run of the device
  firmware and the controller node exchanging the encoded frames;
- **optimiser**: ``scipy.optimize.differential_evolution`` over the law's gains in log10
  (bounds: the device's ``TUNING`` table), a Latin-hypercube initial population of
  :func:`population_size` members drawn from the seed, ``budget // population``
  generations, no early stop and no polish, so exactly ``population * generations``
  evaluations and the same gains for the same seed.
"""

from __future__ import annotations

import math
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from rig import registry
from rig.errors import ConfigError
from rig.sim.lockstep import RunResult, run_lockstep

FAILED_COST = 1.0
"""Cost of a run that trips the fail-safe or diverges (far above any tracking error)."""
COST_TEXT = {
    "hydraulic": "RMS of the true position error xp - r after the skip (m)",
    "gyro": "RMS of the true position errors x - xd, y - yd after the skip (normalised)",
    "electrostatic": "RMS of the true gap error x1 - yd after the skip; contact fails",
}


@dataclass(frozen=True)
class TuneResult:
    device: str
    law: str
    scenario: str
    seed: int
    gains: dict[str, float]
    cost: float
    evaluations: int
    population: int
    generations: int
    seconds: float
    history: list[float] = field(default_factory=list)  # best cost after each evaluation


def space(device: str, law: str) -> dict[str, tuple[float, float]]:
    """The law's tunable gains and their bounds (the device's ``TUNING`` table)."""
    registry.resolve(device, law, None)
    table = getattr(registry.controller_module(device), "TUNING", {})
    if law not in table:
        raise ConfigError(f"no tuning space for {device} law {law!r}; "
                          f"tunable: {', '.join(table) or 'none'}")
    return dict(table[law])


def training_scenario(device: str) -> str:
    mod = registry.controller_module(device)
    name = getattr(mod, "TUNE_SCENARIO", None)
    if name is None:
        raise ConfigError(f"{device} has no tuning task (TUNE_SCENARIO)")
    return name


def population_size(budget: int) -> int:
    """Members per generation: budget / 8 between 5 and 16 (at least two generations)."""
    if budget < 10:
        raise ConfigError(f"tuning budget {budget} too small: at least 10 evaluations")
    return max(5, min(16, budget // 8))


def closed_loop(device: str, law: str, gains: Mapping[str, float], scenario: str, *, seed: int = 0,
                duration: float | None = None, device_options: dict | None = None,
                params: object | None = None) -> RunResult:
    """One lockstep run of ``law`` with ``gains`` (the law's keyword options) on ``scenario``."""
    ctrl = tuned_controller(device, law, scenario, gains)
    return run_lockstep(device, law, scenario, seed=seed, duration=duration,
                        device_options=device_options, params=params, controller=ctrl)


def tuned_controller(device: str, law: str, scenario: str, gains: Mapping[str, float]):
    """The device's built-in ``law`` on ``scenario`` with ``gains`` (its keyword options)."""
    return registry.controller_module(device).Controller(law=law, scenario=scenario, **dict(gains))


def true_errors(res: RunResult) -> list[np.ndarray]:
    """The true tracking errors per axis, from the board's state (not the sensed one)."""
    m, tr = res.monitor, res.truth
    if res.device == "hydraulic":
        return [tr["xp"] - m["r"]]
    if res.device == "gyro":
        return [tr["x"] - m["ref_x"], tr["y"] - m["ref_y"]]
    return [tr["x1"] - m["yd"]]


def cost(res: RunResult) -> float:
    """The tuning cost of one run (module docstring)."""
    if res.firmware.fail_safe or res.t.size == 0:
        return FAILED_COST
    skip = registry.scenarios(res.device)[res.scenario].skip
    sel = res.t >= skip
    sq = [float(np.mean(e[sel] ** 2)) for e in true_errors(res)]
    value = math.sqrt(sum(sq))
    return value if math.isfinite(value) else FAILED_COST


def tune(device: str, law: str, *, budget: int = 80, seed: int = 0, scenario: str | None = None,
         duration: float | None = None,
         progress: Callable[[int, float], None] | None = None) -> TuneResult:
    """Tune ``law``'s gains on the training task with ``budget`` closed-loop evaluations."""
    from scipy.optimize import differential_evolution
    from scipy.stats import qmc

    bounds = space(device, law)
    scenario = scenario or training_scenario(device)
    registry.resolve(device, law, scenario)
    names = list(bounds)
    lo = np.log10([bounds[n][0] for n in names])
    hi = np.log10([bounds[n][1] for n in names])
    pop = population_size(budget)
    generations = budget // pop
    init = qmc.scale(qmc.LatinHypercube(d=len(names), rng=np.random.default_rng(seed)).random(pop), lo, hi)
    history: list[float] = []

    def objective(x: np.ndarray) -> float:
        gains = {n: float(10.0 ** v) for n, v in zip(names, x)}
        c = cost(closed_loop(device, law, gains, scenario, seed=seed, duration=duration))
        history.append(min(c, history[-1]) if history else c)
        if progress is not None:
            progress(len(history), history[-1])
        return c

    t0 = time.monotonic()
    out = differential_evolution(objective, list(zip(lo, hi)), init=init, maxiter=generations - 1,
                                 tol=0.0, atol=0.0, polish=False, updating="immediate",
                                 rng=np.random.default_rng(seed))
    gains = {n: float(10.0 ** v) for n, v in zip(names, out.x)}
    return TuneResult(device, law, scenario, seed, gains, float(out.fun), len(history), pop, generations,
                      time.monotonic() - t0, history)


def write_gains(path: Path, result: TuneResult) -> Path:
    """The gains file ``rig run/reproduce --gains`` read (TOML; floats written exactly)."""
    lines = ["# written by rig tune", f'device = "{result.device}"', f'controller = "{result.law}"', "",
             "[gains]"]
    lines += [f"{k} = {v!r}" for k, v in result.gains.items()]
    lines += ["", "[tuning]", f'scenario = "{result.scenario}"', f"seed = {result.seed}",
              f"evaluations = {result.evaluations}", f"population = {result.population}",
              f"generations = {result.generations}", f"cost = {result.cost!r}",
              f'cost_is = "{COST_TEXT[result.device]}"',
              'optimiser = "scipy.optimize.differential_evolution, log10 gains, LHS init, no polish"', ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))
    return path


@dataclass(frozen=True)
class Gains:
    """A gains file: which device and law, the law's keyword options, how they were found."""

    device: str
    controller: str
    gains: dict[str, float]
    tuning: dict[str, Any]


def load_gains(path: Path | str) -> Gains:
    """Read a gains file of :func:`write_gains`; unknown gains of the law raise ConfigError.

    ``Controller(law=g.controller, scenario=..., **g.gains)`` is the tuned law.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"gains file {path}: {exc}") from None
    try:
        device, law, gains = data["device"], data["controller"], data["gains"]
    except KeyError as exc:
        raise ConfigError(f"gains file {path}: missing {exc.args[0]!r}") from None
    registry.resolve(device, law, None)
    return Gains(device, law, check_gains(device, law, gains, f"gains file {path}"), dict(data.get("tuning", {})))


def check_gains(device: str, law: str, gains: object, where: str) -> dict[str, float]:
    """``gains`` as ``law``'s keyword options, checked as input from anywhere (a gains file, a
    recording's settings): names the law takes, finite numbers; else a ConfigError naming the key,
    prefixed with ``where``."""
    if not isinstance(gains, dict):
        raise ConfigError(f"{where}: gains must map names to numbers, got {type(gains).__name__}")
    out: dict[str, float] = {}
    for key, value in gains.items():
        if not isinstance(key, str) or key in ("law", "scenario"):  # Controller's own arguments
            raise ConfigError(f"{where}: {key!r} is not a gain of {device} law {law}")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: gain {key!r} must be a number, got {value!r}")
        try:
            out[key] = float(value)
        except OverflowError:  # an integer beyond any float
            out[key] = math.inf
        if not math.isfinite(out[key]):
            raise ConfigError(f"{where}: gain {key!r} must be finite, got {value!r}")
    try:  # the law itself names an unknown option
        registry.controller_module(device).Controller(law=law, **out)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
    return out


def gains_for(path: Path | str, device: str, law: str | None) -> Gains:
    """The gains file ``path`` for ``device`` and ``law`` (None: the file's law); another's raises.

    The ConfigError is one line naming the file's device and law and the run's.
    """
    g = load_gains(path)
    if g.device != device or (law is not None and g.controller != law):
        raise ConfigError(f"gains file {path} is for {g.device} law {g.controller}, not "
                          f"{device}{'' if law is None else ' law ' + law}")
    return g


def resolve_with_gains(device: str, law: str | None, scenario: str | None,
                       path: Path | str | None) -> tuple[str, str, Gains | None]:
    """``registry.resolve`` for a run that may take a gains file: the law is the file's unless
    ``law`` names it (and then must match it)."""
    gains = None if path is None else gains_for(path, device, law)
    law, scenario = registry.resolve(device, law or (gains and gains.controller), scenario)
    return law, scenario, gains


def gains_text(gains: Mapping[str, float]) -> str:
    """``k1 = 1891, k2 = 545.9``: a law's gains in one line."""
    return ", ".join(f"{k} = {v:.4g}" for k, v in gains.items())
