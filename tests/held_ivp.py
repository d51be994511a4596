"""solve_ivp under a zero-order-held input, the reference the plant steppers are compared with."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from itertools import groupby

import numpy as np
from scipy.integrate import solve_ivp


def held_states(f: Callable, inputs: Sequence[tuple], x0: Sequence[float], h: float, *args,
                **options) -> list[np.ndarray]:
    """The state at the end of each tick of ``h`` with ``inputs[k]`` held over tick k.

    The integrator restarts where the input changes, as a held input makes it: a run of ticks
    with one input is one solve (the same ODE, its states at the tick ends), a changing input
    one solve per tick.  ``f(t, x, u, *args)``; ``options`` go to solve_ivp (method, rtol, atol).
    """
    x, k, out = np.asarray(x0, float), 0, []
    for u, run in groupby(inputs):
        n = sum(1 for _ in run)
        ends = h * np.arange(k + 1, k + n + 1)
        states = solve_ivp(f, (k * h, ends[-1]), x, t_eval=ends, args=(u, *args), **options).y.T
        out.extend(states)
        x, k = states[-1], k + n
    return out
