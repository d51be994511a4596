"""The z-axis MEMS gyroscope plant in normalised time (Lu & Fei 2017, eq. (4)).

    q'' + (D + 2 Omega) q' + K q = u + d,   q = [x, y],  state X = [x, y, x', y']

Time is tau = w0 t (w0 = 1000 rad/s).  The rig advances ``dtau = 1e-3`` model
units per 1 ms tick, i.e. 1 us of the real device per 1 ms of wall time: the
emulation runs in **slow motion by a factor of 1000**.  The resonances
(sqrt(eig K) = 18.2 and 23.6 rad per model unit, 2.9 and 3.8 kHz physical) are
2.4 % of a tick's phase at most, so a few RK4 sub-steps per tick are exact to
far below the pick-off's resolution (tests/test_plant_gyro.py measures it).

The force input is held over the tick (zero-order hold).  The only physical
limit of the drive ASIC is its output saturation (``drive_limit``), applied by
:func:`saturate`; the proof mass has no end stop in the paper's model.
"""

from __future__ import annotations

from typing import Callable, Sequence

from firmware_sim.gyro.params import GyroParams

try:  # the same stepper in C (firmware_sim/gyro/_stepper.c), bit for bit; optional
    from firmware_sim.gyro._stepper import Stepper as _CStepper
except ImportError:
    _CStepper = None

State = tuple[float, float, float, float]
TickStepper = Callable[[State, float, float], State]


def dynamics(t: float, x: Sequence[float], u: Sequence[float], p: GyroParams) -> list[float]:
    """State derivative ``X' = f(X, u)``; pure (``t`` unused: the model is time invariant).

    Args:
        t: model time (kept for the ``solve_ivp`` signature).
        x: state ``[x, y, x', y']``.
        u: total force per axis ``[ux + dx, uy + dy]`` (command plus disturbance).
        p: parameters.
    """
    qx, qy, vx, vy = x[0], x[1], x[2], x[3]
    (kxx, kxy), (_, kyy) = p.stiffness()
    (cxx, cxy), (cyx, cyy) = p.damping_coriolis()
    return [vx, vy,
            u[0] - kxx * qx - kxy * qy - cxx * vx - cxy * vy,
            u[1] - kxy * qx - kyy * qy - cyx * vx - cyy * vy]


def saturate(value: float, limit: float) -> float:
    """Clip to ``[-limit, limit]``; NaN becomes 0 (the DAC cannot output it)."""
    if value != value:
        return 0.0
    return limit if value > limit else -limit if value < -limit else value


def make_stepper(p: GyroParams, dt: float, substeps: int = 2, *, compiled: bool = True) -> TickStepper:
    """A per-tick RK4 stepper on Python floats: ``step(state, fx, fy) -> state``.

    The matrix entries are bound once as locals; the per-tick path has no
    numpy, no allocation but the result tuple.  ``fx, fy`` (total force) are
    held over the tick.  ``compiled``: the stepper in C where the extension is
    built (the same bits; see ``_stepper.c``), else in Python;
    :func:`runs_in_c` says which one a stepper is.
    """
    if substeps < 1:
        raise ValueError(f"gyro plant substeps {substeps!r} must be >= 1")
    (kxx, kxy), (_, kyy) = p.stiffness()
    (cxx, cxy), (cyx, cyy) = p.damping_coriolis()
    h = dt / substeps
    h2, h6 = 0.5 * h, h / 6.0
    n = substeps
    if compiled and _CStepper is not None:
        return _CStepper((kxx, kxy, kyy, cxx, cxy, cyx, cyy), (h, h2, h6), n).step

    def step(s: State, fx: float, fy: float) -> State:
        qx, qy, vx, vy = s
        for _ in range(n):
            a1x = fx - kxx * qx - kxy * qy - cxx * vx - cxy * vy
            a1y = fy - kxy * qx - kyy * qy - cyx * vx - cyy * vy
            px, py, ux, uy = qx + h2 * vx, qy + h2 * vy, vx + h2 * a1x, vy + h2 * a1y
            a2x = fx - kxx * px - kxy * py - cxx * ux - cxy * uy
            a2y = fy - kxy * px - kyy * py - cyx * ux - cyy * uy
            px, py, wx, wy = qx + h2 * ux, qy + h2 * uy, vx + h2 * a2x, vy + h2 * a2y
            a3x = fx - kxx * px - kxy * py - cxx * wx - cxy * wy
            a3y = fy - kxy * px - kyy * py - cyx * wx - cyy * wy
            px, py, zx, zy = qx + h * wx, qy + h * wy, vx + h * a3x, vy + h * a3y
            a4x = fx - kxx * px - kxy * py - cxx * zx - cxy * zy
            a4y = fy - kxy * px - kyy * py - cyx * zx - cyy * zy
            qx += h6 * (vx + 2.0 * (ux + wx) + zx)
            qy += h6 * (vy + 2.0 * (uy + wy) + zy)
            vx += h6 * (a1x + 2.0 * (a2x + a3x) + a4x)
            vy += h6 * (a1y + 2.0 * (a2y + a3y) + a4y)
        return (qx, qy, vx, vy)

    return step


def runs_in_c(step: TickStepper) -> bool:
    """True when ``step`` (from :func:`make_stepper`) is the C stepper."""
    return _CStepper is not None and isinstance(getattr(step, "__self__", None), _CStepper)
