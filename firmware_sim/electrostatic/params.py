"""Parameters of the bidirectional parallel-plate electrostatic microactuator.

Tee, Ge, Tay, IEEE TCST 2009 ; docs/models.md section 3.
No number survived in the paper's text: the physical numbers are RECONSTRUCTED
([rec]), physically consistent but not the paper's.  Correct them here, in one
place.  Sources: [paper] stands in the paper's text, [lit] standard physics or
the group's other work, [rec] reconstructed for the rig (docs/models.md).

Physical units (SI) throughout; the scaled model (x1 = x/g0, tau = w0 t) is
derived by :mod:`firmware_sim.electrostatic.plant`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Protocol


class UniformSource(Protocol):
    """Anything with ``uniform(a, b)``: ``random.Random`` or ``numpy.random.Generator``."""

    def uniform(self, a: float, b: float) -> float: ...


# The constants the paper calls uncertain (section II: m, eps, A, k, xi; g0 and d
# vary from unit to unit too).  The time scale and the drive stage are not varied.
# The spread covers what the paper treats as unknown: the dynamics (stiffness, mass, damping) and
# the electrostatic input gain.  The geometry (g0, d) is known by design: it defines the
# constraint the controller is told to keep, as in the paper.
SPREAD_FIELDS = ("eps", "area", "k", "m", "xi")


@dataclass(frozen=True)
class ElectrostaticParams:
    """Plant ``m x'' = -k (x - g0) - b(x) x' - eps A Va^2/(2x^2) + eps A Vb^2/(2(2g0-x)^2)``."""

    eps: float = 8.854e-12   # [lit] permittivity of air, F/m
    area: float = 4e-8       # [rec] plate area A, m^2 (200 um square)
    g0: float = 2e-6         # [rec] gap to the top electrode at zero voltage, m
    d: float = 0.2e-6        # [rec] insulating layer on each electrode, m (0.1 g0)
    k: float = 1.0           # [rec] spring constant, N/m
    m: float = 1.9e-10       # [rec] plate mass, kg: w0 = sqrt(k/m) = 7.25e4 rad/s
    xi: float = 1.1e-22      # [rec] squeeze-film coefficient of eq. (5), N s m^2 (zeta ~ 0.5 at g0)
    v_max: float = 20.0      # [rec] drive range per electrode, V (16-bit DAC)
    dtau: float = 1e-2       # [rec] model time tau = w0 t per 1 ms tick (docs/models.md time scale)
    velocity_range: float = 0.65  # [rec] velocity pick-off range, m/s (DBC int16)
    noise_level: float = 0.005    # [rec] n of "n * uniform(-1, 1)" on x1 (paper Figs. 11-12; 0.005 or 0.01)

    @property
    def w0(self) -> float:
        """Natural frequency sqrt(k/m), rad/s: the time scale tau = w0 t."""
        return math.sqrt(self.k / self.m)

    @property
    def slow_motion(self) -> float:
        """Wall time per physical time: 1 ms tick / (dtau / w0), about 7,250."""
        return 1e-3 * self.w0 / self.dtau

    @property
    def input_gain(self) -> float:
        """eps A / (2 m w0^2 g0^3): scaled force per V^2 at unit scaled gap (docs/models.md u)."""
        return self.eps * self.area / (2.0 * self.m * self.w0 ** 2 * self.g0 ** 3)

    @property
    def damping_gain(self) -> float:
        """xi / (2 m w0 g0^3): the scaled squeeze-film coefficient (about 0.5)."""
        return self.xi / (2.0 * self.m * self.w0 * self.g0 ** 3)

    @property
    def pull_in_voltage(self) -> float:
        """One-sided static pull-in voltage, V: sqrt(8 k g0^3 / (27 eps A)) (at x = 2 g0/3)."""
        return math.sqrt(8.0 * self.k * self.g0 ** 3 / (27.0 * self.eps * self.area))

    def spread(self, rng: UniformSource, fraction: float) -> "ElectrostaticParams":
        """A seeded variation: each of SPREAD_FIELDS times ``1 + uniform(-fraction, fraction)``."""
        if not 0.0 <= fraction < 1.0:
            raise ValueError(f"electrostatic parameter spread fraction {fraction!r}: expected 0 <= f < 1")
        return replace(self, **{f: getattr(self, f) * (1.0 + rng.uniform(-fraction, fraction))
                                for f in SPREAD_FIELDS})

    def as_dict(self) -> dict[str, float]:
        """Every field by name (for recording the run's settings)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


NOMINAL = ElectrostaticParams()
