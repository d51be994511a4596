"""MEMS gyroscope (Lu, Fei 2017): tracking and observer error, on the emulated ASIC.

The shape to reproduce: both axes track (RMS error over the second half below
1 % of the reference amplitude) with the sinusoidal and with the random
disturbance, using measured positions only; the observer's position error
stays bounded.

The neural observer, as the paper sets it (40 nodes at one centre), learns nothing:
its Gaussians are ~1e-5 on the trajectory, and the robust term carries f_m + d.
Beside it run the same law with a network that learns (``gyro_observer.LEARNING``:
196 nodes over the references' torus, sigma-modification), at the paper's boundary
layer (``rbf-learn``) and at a 5x wider one (``rbf-smooth``, 1/5 the robust term's
gain on the pick-off's quantisation), and the paper's network at the wider layer
(``rbf-wide``).  Measured: how much of f_m = (K_nom - K) q + (C_nom - C) q' the
network explains, its weights' norm, tracking, and the drive's change per tick.
d(t) is not a function of the state, so no state-fed network can learn it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from controllers.gyro.observer import LEARNING, NOMINAL_C, NOMINAL_K
from rig.sim.reproduce import Case, CaseResult, after, figure, finish_axes, format_table, plot_errors, save

AMPLITUDE = {"x": 1.0, "y": 1.2}  # xd = sin(4.17 tau), yd = 1.2 sin(5.11 tau) [lit]
WIDE_PHI = 1e-2  # the robust term's boundary layer, 5x the paper law's 2e-3
VARIANTS: dict[str, tuple[str, dict]] = {  # label -> (law, options)
    "rbf-bs": ("rbf-bs", {}), "pd": ("pd", {}),
    "rbf-learn": ("rbf-bs", dict(LEARNING)),
    "rbf-smooth": ("rbf-bs", {**LEARNING, "phi": WIDE_PHI}),
    "rbf-wide": ("rbf-bs", {"phi": WIDE_PHI}),
}
FAST = {"rbf-fast": {**LEARNING, "f": 1e7}, "rbf-fast-nosm": {**LEARNING, "f": 1e7, "kappa": 0.0}}
"""F = 1e7 with and without sigma-modification (sine only)."""
CASES = [Case(f"{v} {sc}", law, sc, gains=g) for v, (law, g) in VARIANTS.items() for sc in ("sine", "random")] + [
    Case("rbf-bs nominal", "rbf-bs", "nominal")] + [Case(f"{v} sine", "rbf-bs", "sine", gains=g) for v, g in FAST.items()]
SKIP = 15.0
EV_WINDOW = 2.5  # tau: explained variance over time, per window


def f_m(r: CaseResult) -> np.ndarray:
    """The true model error f_m per axis (2 x ticks): nominal minus true K q + (D + 2 Omega) q'."""
    p = r.run.firmware.device.params
    tr = r.run.truth
    dk = np.array(NOMINAL_K) - np.array(p.stiffness())
    dc = np.array(NOMINAL_C) - np.array(p.damping_coriolis())
    return dk @ np.vstack([tr["x"], tr["y"]]) + dc @ np.vstack([tr["vx"], tr["vy"]])


def _fhat(r: CaseResult) -> np.ndarray:
    m = r.run.monitor
    return np.vstack([m["fhat_x"], m["fhat_y"]]) if "fhat_x" in m else np.zeros((2, r.run.t.size))


def explained(target: np.ndarray, estimate: np.ndarray) -> float:
    """1 - |target - estimate|^2 / |target - mean|^2 over both axes (1: all of it; <= 0: none)."""
    dev = float(np.sum((target - target.mean(axis=1, keepdims=True)) ** 2))
    return float(1.0 - np.sum((target - estimate) ** 2) / dev) if dev > 0 else float("nan")  # nan: no f_m


def explained_fm(r: CaseResult) -> float:
    """How much of f_m the network explains over the second half."""
    sel = after(r.run, SKIP)
    return explained(f_m(r)[:, sel], _fhat(r)[:, sel])


def explained_over_time(r: CaseResult) -> tuple[np.ndarray, np.ndarray]:
    t, f, fh = r.run.t, f_m(r), _fhat(r)
    edges = np.arange(0.0, t[-1] - EV_WINDOW / 2, EV_WINDOW)
    return edges + EV_WINDOW, np.array([explained(f[:, s], fh[:, s]) for s in
                                        ((t >= a) & (t < a + EV_WINDOW) for a in edges)])


def d_correlation(r: CaseResult) -> float:
    """Largest |correlation| of the network's output with the disturbance d(t), per axis, second half."""
    sel, fh = after(r.run, SKIP), _fhat(r)
    out = 0.0
    for n, axis in enumerate("xy"):
        d = r.run.truth[f"d{axis}"][sel]
        if np.std(fh[n, sel]) > 0 and np.std(d) > 0:
            out = max(out, abs(float(np.corrcoef(fh[n, sel], d)[0, 1])))
    return out


def drive_step(r: CaseResult) -> float:
    """RMS change of the drive per tick over the second half, both axes (smoothness of the control force)."""
    sel, m = after(r.run, SKIP), r.run.monitor
    return float(np.sqrt(np.mean([np.mean(np.diff(m[f"u_{a}"][sel]) ** 2) for a in "xy"])))


OBSERVED = {"x": "xhat", "y": "yhat", "vx": "vxhat", "vy": "vyhat"}  # true state -> observer's estimate


def observer_errors(r: CaseResult) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The observer's errors q - q^, q' - q'^ per state, at the samples 1.. (time, state -> error).

    The observer's ``xhat`` after step k is its prediction for the next sample
    (it propagates over the held drive), so it is compared with the true
    state at sample k + 1.
    """
    res = r.run
    return res.t[1:], {s: res.truth[s][1:] - res.monitor[key][:-1] for s, key in OBSERVED.items()}


def observer_error(r: CaseResult) -> float:
    """max |q - q^| over the second half (NaN: no observer)."""
    if "xhat" not in r.run.monitor:
        return float("nan")
    t, err = observer_errors(r)
    sel = t >= SKIP
    return float(max(np.abs(err["x"][sel]).max(), np.abs(err["y"][sel]).max()))


def rms_percent(r: CaseResult, axis: str) -> float:
    return 100.0 * r.indices[f"RMS_{axis}"] / AMPLITUDE[axis]


def checks_of(rms: dict[str, dict[str, float]], obs: dict[str, float], ev: dict[str, float] | None = None,
              du: dict[str, float] | None = None, dcorr: dict[str, float] | None = None) -> dict[str, bool]:
    """Claims on the RMS errors (% of amplitude, per label and axis), observer errors, explained variance
    of f_m, drive change per tick and the network's correlation with d(t), per label."""
    dist = ("sine", "random")
    ev, du, dcorr = ev or {}, du or {}, dcorr or {}
    return {"rbf-bs: RMS error < 1 % of amplitude on both axes, both disturbances":
                all(rms[f"rbf-bs {sc}"][a] < 1.0 for sc in dist for a in "xy"),
            "rbf-bs: RMS error at most a quarter of PD's, both axes, both disturbances":
                all(rms[f"rbf-bs {sc}"][a] <= 0.25 * rms[f"pd {sc}"][a] for sc in dist for a in "xy"),
            "observer position error bounded (< 1e-3)": all(obs[f"rbf-bs {sc}"] < 1e-3 for sc in dist),
            "random disturbance: larger error than the sinusoidal one (the paper), by 10 % or more":
                all(rms["rbf-bs random"][a] > 1.1 * rms["rbf-bs sine"][a] for a in "xy"),
            "paper's observer: the network explains under 5 % of f_m (the robust term carries it)":
                all(ev[f"rbf-bs {sc}"] < 0.05 for sc in dist),
            "learning observer: the network explains over 30 % of f_m (rbf-learn) and over 80 % (rbf-smooth), "
            "both disturbances":
                all(ev[f"rbf-learn {sc}"] > 0.3 and ev[f"rbf-smooth {sc}"] > 0.8 for sc in dist),
            "learning observer: tracking RMS below the paper observer's, both axes, both disturbances":
                all(rms[f"rbf-learn {sc}"][a] < rms[f"rbf-bs {sc}"][a] for sc in dist for a in "xy"),
            "learning observer, 5x wider layer: drive change per tick under 1/3 of the paper law's, "
            "tracking RMS within 1.25x of it":
                all(du[f"rbf-smooth {sc}"] < du[f"rbf-bs {sc}"] / 3 for sc in dist)
                and all(rms[f"rbf-smooth {sc}"][a] <= 1.25 * rms[f"rbf-bs {sc}"][a] for sc in dist for a in "xy"),
            "the wider layer needs the learning network: the paper's network there tracks 2x worse":
                all(rms[f"rbf-wide {sc}"][a] > 2 * rms[f"rbf-smooth {sc}"][a] for sc in dist for a in "xy"),
            "random d(t), white per tick: the network does not learn it (|corr(f^, d)| < 0.1)":
                all(dcorr[f"rbf-{v} random"] < 0.1 for v in ("learn", "smooth")),
            "sine d(t), slower than the adaptation: the weights follow it in time (|corr(f^, d)| > 0.2)":
                all(dcorr[f"rbf-{v} sine"] > 0.2 for v in ("learn", "smooth")),
            "sigma-modification keeps F = 1e7 learning (f_m explained > 0.3), without it the weights drift "
            "(explained < 0)": ev["rbf-fast sine"] > 0.3 and ev["rbf-fast-nosm sine"] < 0.0,
            "smooth control force (the paper): the RBF law's drive changes per tick at most 2x PD's":
                all(min(du[f"rbf-{v} {sc}"] for v in ("bs", "learn", "smooth")) <= 2 * du[f"pd {sc}"]
                    for sc in dist)}


FINDINGS = {"rbf-bs: RMS error < 1 % of amplitude on both axes, both disturbances": True,
            "rbf-bs: RMS error at most a quarter of PD's, both axes, both disturbances": True,
            "observer position error bounded (< 1e-3)": True,
            "random disturbance: larger error than the sinusoidal one (the paper), by 10 % or more": False,
            "paper's observer: the network explains under 5 % of f_m (the robust term carries it)": True,
            "learning observer: the network explains over 30 % of f_m (rbf-learn) and over 80 % (rbf-smooth), "
            "both disturbances": True,
            "learning observer: tracking RMS below the paper observer's, both axes, both disturbances": True,
            "learning observer, 5x wider layer: drive change per tick under 1/3 of the paper law's, "
            "tracking RMS within 1.25x of it": True,
            "the wider layer needs the learning network: the paper's network there tracks 2x worse": True,
            "random d(t), white per tick: the network does not learn it (|corr(f^, d)| < 0.1)": True,
            "sine d(t), slower than the adaptation: the weights follow it in time (|corr(f^, d)| > 0.2)": True,
            "sigma-modification keeps F = 1e7 learning (f_m explained > 0.3), without it the weights drift "
            "(explained < 0)": True,
            "smooth control force (the paper): the RBF law's drive changes per tick at most 2x PD's": False}


def checks(r: dict[str, CaseResult]) -> dict[str, bool]:
    return checks_of({k: {a: rms_percent(v, a) for a in "xy"} for k, v in r.items()},
                     {k: observer_error(v) for k, v in r.items()}, {k: explained_fm(v) for k, v in r.items()},
                     {k: drive_step(v) for k, v in r.items()}, {k: d_correlation(v) for k, v in r.items()})


def table(r: dict[str, CaseResult]) -> str:
    rows = [[label, rms_percent(res, "x"), rms_percent(res, "y"), observer_error(res), explained_fm(res),
             float(res.run.monitor["w_norm"][-1]) if "w_norm" in res.run.monitor else float("nan"),
             d_correlation(res), drive_step(res)] for label, res in r.items()]
    return "\n".join(["Gyroscope, second half of each 30-unit run (tau = w0 t), through the frames",
                      format_table(["law / disturbance", "ex % amp", "ey % amp", "max |q - q^|",
                                    "f_m explained", "|W^| end", "|corr(f^, d)|", "drive change/tick RMS"], rows),
                      "rbf-bs: the paper's observer; rbf-learn: 196 nodes over the references' torus, F 1e6, "
                      "sigma-modification; rbf-smooth: rbf-learn with a 5x wider boundary layer (1e-2); "
                      "rbf-wide: the paper's observer with that layer; rbf-fast(-nosm): rbf-learn at F 1e7 with (without) "
                      "sigma-modification.  d(t) is not a function of the state: no state-fed network "
                      "can learn it; the sine d (1 rad per tau) is slow enough for the weights to follow in "
                      "time (|corr(f^, d)| 0.3-0.5), the random one (white per tick) is not."])


def plots(r: dict[str, CaseResult], out: Path) -> list[Path]:
    fig, axes = figure(3, 2)
    for col, sc in enumerate(("sine", "random")):
        res = r[f"rbf-bs {sc}"].run
        for row, axis in enumerate("xy"):
            ax = axes[row][col]
            ax.plot(res.t, res.monitor[f"ref_{axis}"], "k:", lw=1, label="reference")
            ax.plot(res.t, res.monitor[f"ref_{axis}"] + res.monitor[f"err_{axis}"], lw=0.8, label="measured")
            ax.set_ylabel(f"{axis} ({sc} disturbance)")
            ax.legend(fontsize=7)
        ax = axes[2][col]
        ax.plot(res.t, res.monitor["err_x"], lw=0.6, label="e_x")
        ax.plot(res.t, res.monitor["err_y"], lw=0.6, label="e_y")
        ax.set_ylim(-0.05, 0.05)
        ax.set_ylabel("tracking error")
        ax.set_xlabel("tau")
        ax.legend(fontsize=7)
    paths = [save(fig, out / "reproduce-gyro-tracking.png")]
    fig, axes = figure(2, 2)
    for v in ("rbf-bs", "rbf-learn", "rbf-smooth"):
        res = r[f"{v} sine"]
        axes[0][0].plot(*explained_over_time(res), "o-", ms=3, label=v)
        axes[0][1].plot(res.run.t, res.run.monitor["w_norm"], lw=0.9, label=v)
    axes[0][0].set_ylim(-0.2, 1.0)
    axes[0][0].set_ylabel(f"f_m explained ({EV_WINDOW:g}-tau windows)")
    axes[0][1].set_ylabel("|W^| (Frobenius)")
    smooth = r["rbf-smooth sine"]
    sel = smooth.run.t >= smooth.run.t[-1] - 3.0
    axes[1][0].plot(smooth.run.t[sel], f_m(smooth)[0][sel], "k", lw=1, label="f_m,x (true)")
    axes[1][0].plot(smooth.run.t[sel], _fhat(smooth)[0][sel], lw=0.9, label="f^_x (rbf-smooth)")
    axes[1][0].plot(smooth.run.t[sel], smooth.run.truth["dx"][sel], ":", lw=0.9, label="d_x (not learnable)")
    axes[1][0].set_ylabel("force (normalised)")
    for v in ("rbf-bs", "rbf-smooth", "pd"):
        res = r[f"{v} sine"].run
        axes[1][1].plot(res.t[sel][1:], np.diff(res.monitor["u_x"][sel]), lw=0.5, label=v)
    axes[1][1].set_ylabel("drive change per tick, x")
    finish_axes(axes, "tau")
    paths.append(save(fig, out / "reproduce-gyro-observer.png"))
    paths.append(estimation_plot(r, out / "reproduce-gyro-estimation.png"))
    return paths


def estimation_plot(r: dict[str, CaseResult], path: Path) -> Path:
    """The neural observer's position and velocity errors over time, per disturbance and network."""
    fig, axes = figure(2, 2)
    for col, sc in enumerate(("sine", "random")):
        errs = {v: observer_errors(r[f"{v} {sc}"]) for v in ("rbf-bs", "rbf-learn", "rbf-smooth")}
        for row, (states, unit) in enumerate(((("x", "y"), "|q - q^|"), (("vx", "vy"), "|q' - q'^|"))):
            plot_errors(axes[row][col], {v: (t, np.hypot(*(e[s] for s in states))) for v, (t, e) in errs.items()},
                        f"{unit}, RMS per {EV_WINDOW / 5:g} tau", f"observer error, {sc} disturbance",
                        window=EV_WINDOW / 5)
    finish_axes(axes, "tau")
    return save(fig, path)
