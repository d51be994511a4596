"""Parameters of the z-axis MEMS vibratory gyroscope (Lu & Fei 2017; docs/models.md section 2).

Everything is in the paper's normalised units: lengths in q0 = 1 um, time
tau = w0 t with w0 = 1000 rad/s, forces divided by m q0 w0^2.  Each field says
where its number comes from: [paper] stands in the paper's text, [lit] is the
Fei group's standard set (m = 1.8e-7 kg, kxx = 63.955, kyy = 95.92,
kxy = 12.779 N/m, dxx = dyy = 1.8e-6, dxy = 3.6e-7 N s/m), [rec] is
reconstructed for the rig.  The paper's text lost its parameter list, so most
numbers are [lit]; correct them here, in one place.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Protocol


class UniformSource(Protocol):
    """Anything with ``uniform(a, b)``: ``random.Random`` or ``numpy.random.Generator``."""

    def uniform(self, a: float, b: float) -> float: ...


# The fields a parameter spread varies: stiffness and damping, the f_m of the paper
# (Assumption 1: Delta A X = B f_m).  Omega_z is the measurand, not a plant tolerance.
SPREAD_FIELDS = ("wx2", "wy2", "wxy", "dxx", "dyy", "dxy")


@dataclass(frozen=True)
class GyroParams:
    """Normalised gyroscope model ``q'' + (D + 2 Omega) q' + K q = u + d``."""

    wx2: float = 355.3      # [lit] kxx / (m w0^2) = 63.955 / (1.8e-7 * 1e6)
    wy2: float = 532.9      # [lit] kyy / (m w0^2) = 95.92 / 0.18
    wxy: float = 70.99      # [lit] kxy / (m w0^2) = 12.779 / 0.18 (fabrication asymmetry)
    dxx: float = 0.01       # [lit] dxx / (m w0) = 1.8e-6 / 1.8e-4
    dyy: float = 0.01       # [lit] dyy / (m w0)
    dxy: float = 0.002      # [lit] dxy / (m w0) = 3.6e-7 / 1.8e-4
    omega_z: float = 0.1    # [paper] Omega_z / w0 = 100 rad/s / 1000 rad/s
    q0: float = 1e-6        # [paper] reference length, m (1 um)
    w0: float = 1000.0      # [paper] reference frequency, rad/s ("1 kHz" read as 1000 rad/s, docs/models.md)
    dtau: float = 1e-3      # [rec] model time per 1 ms tick: slow motion by w0 * 1e-3 s = 1000
    drive_limit: float = 3000.0  # [rec] ASIC drive saturation, normalised force (DBC: LSB 0.1)
    pos_lsb: float = 1e-4   # [rec] pick-off resolution, normalised position (DBC LSB; 0.1 nm)
    force_lsb: float = 0.1  # [rec] drive DAC resolution, normalised force (DBC LSB)
    dist_amplitude: float = 10.0   # [paper] d = 10 sin(w tau) or 10 x random, per axis
    dist_omega: float = 1.0        # [rec] the text keeps "sin(w t)" but lost w
    ref_amp_x: float = 1.0         # [lit] xd = sin(4.17 tau)
    ref_omega_x: float = 4.17      # [lit]
    ref_amp_y: float = 1.2         # [lit] yd = 1.2 sin(5.11 tau)
    ref_omega_y: float = 5.11      # [lit]
    spread_default: float = 0.1    # [rec] +-10 % on K and D when a scenario asks for f_m

    @property
    def slow_motion(self) -> float:
        """Wall time per model time: 1 ms tick / (dtau / w0) = 1000 by default."""
        return 1e-3 * self.w0 / self.dtau

    def stiffness(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """K = [[wx^2, wxy], [wxy, wy^2]]."""
        return ((self.wx2, self.wxy), (self.wxy, self.wy2))

    def damping_coriolis(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """D + 2 Omega, Omega = [[0, -Oz], [Oz, 0]] (the paper's A matrix rows 2 and 4)."""
        oz = self.omega_z
        return ((self.dxx, self.dxy - 2 * oz), (self.dxy + 2 * oz, self.dyy))

    def natural_frequencies(self) -> tuple[float, float]:
        """Undamped, uncoupled-by-Coriolis frequencies: sqrt of the eigenvalues of K."""
        mean = 0.5 * (self.wx2 + self.wy2)
        half = math.hypot(0.5 * (self.wx2 - self.wy2), self.wxy)
        return (math.sqrt(mean - half), math.sqrt(mean + half))

    def spread(self, rng: UniformSource, fraction: float) -> "GyroParams":
        """A copy with each of :data:`SPREAD_FIELDS` scaled by ``1 + fraction * U(-1, 1)``.

        Args:
            rng: seeded source of uniform numbers (``random.Random(seed)``).
            fraction: relative half-width, e.g. 0.1 for +-10 %; 0 returns ``self``.
        """
        if not 0.0 <= fraction < 1.0:
            raise ValueError(f"gyro parameter spread fraction {fraction!r} not in [0, 1)")
        if fraction == 0.0:
            return self
        changes = {name: getattr(self, name) * (1.0 + fraction * rng.uniform(-1.0, 1.0))
                   for name in SPREAD_FIELDS}
        return replace(self, **changes)


NOMINAL = GyroParams()
PARAM_NAMES = tuple(f.name for f in fields(GyroParams))
