"""Parameters of the servo valve board's plant: valve-controlled single-rod cylinder.

Source: Wang et al., ISA Trans. 2022 (Wang et al., ISA Trans. 119 (2022)) and
docs/models.md section 1.  Every field says where its number comes from:

- [paper]  stands in the paper's text (Tables 1 and 3, section 5),
- [lit]    the standard value of the literature,
- [rec]    reconstructed here: physically consistent, not the paper's.  The paper's PDF
           text garbled these; correct them here, in one place.

All values in SI units (m, kg, s, Pa, m^3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Protocol

BETA_RIG = 1.5e8
"""Effective bulk modulus of the paper's rig (Table 3) [paper]: the emulator's default."""
BETA_SIM = 6e8
"""Effective bulk modulus of the paper's simulation (Table 1) [paper]: selectable."""
FC_REC = 20.0
"""Coulomb friction of a 16 mm cylinder's seals, N [rec] (about 1 % of the 30 bar stall force)."""
F_LOAD_REC = 50.0
"""Gravity of the arm and its 1.039 kg mass seen at the piston, N [rec] (lever ratio ~5)."""


class UniformSource(Protocol):
    """Anything with ``uniform(a, b)``: ``random.Random`` or ``numpy.random.Generator``."""

    def uniform(self, a: float, b: float) -> float: ...


@dataclass(frozen=True)
class HydraulicParams:
    """The cylinder, valve, supply and sensors of the servo valve board.

    Attributes:
        m: load mass, kg [paper] (section 5: 1.039 kg driven by the elbow actuator).
        A1: piston (cap side) area, m^2 [paper] (Tables 1, 3: 2.01e-4; 16 mm bore).
        A2: annulus (rod side) area, m^2 [paper] (Tables 1, 3: 1.23e-4; 10 mm rod).
        b: viscous friction, N s/m [paper] (Table 1: 30).
        Vh: hose (dead) volume per side, m^3 [paper] (Tables 1, 3: 2e-5).
        beta: effective bulk modulus, Pa [paper] (rig 1.5e8, Table 3; simulation 6e8, Table 1).
        rho: oil density, kg/m^3 [paper] (Table 1: 900; enters only through kq).
        Ps: supply pressure, Pa [paper] (30 bar, section 5 and Table 1).
        Pr: return pressure, Pa [paper] (Tables 1, 3: 1e5).
        Ci: internal leakage, m^3/(s Pa) [paper] (Table 1: 5e-15 L/min/Pa, converted; negligible).
        L: stroke, m [rec] (the text's "8e-4 m" is garbled; the references reach 65 mm).
        kq: valve flow gain at full spool, m^3/(s sqrt(Pa)) [rec]: Moog D633, 5 L/min at
            35 bar per land, kq = Qn / sqrt(35e5) (from the text's garbled "0.083").
        wv: valve natural frequency, rad/s [paper] (Table 1 "887364", read as 887.364;
            Table 3 says a 150 Hz bandwidth, partly garbled).
        zv: valve damping ratio [paper] (Tables 1, 3: 0.998).
        dp_reg: pressure difference below which the orifice sqrt is regularised, Pa [rec]
            (0.1 bar: R = dp / (dp^2 + dp_reg^2)^(1/4), smooth, within 0.25 % of sqrt
            beyond 10 dp_reg).
        Fc: Coulomb friction of the seals, N [rec] (0 by default; Remark 8 names the
            rig's friction but no number survived: ``FC_REC`` is a plausible value).
        v_coulomb: velocity of the smooth Coulomb zone, m/s [rec] (tanh(v / v_coulomb)).
        F_load: constant load force against extension, N [rec] (0 by default; the arm's
            gravity, Remark 8: ``F_LOAD_REC`` is a plausible value).
        pos_range: position sensor range (LVDT over the stroke), m [rec].
        pos_bits: position sensor resolution, bits [rec] (16-bit).
        p_range: pressure sensor range, Pa [rec] (0..40 bar).
        p_bits: pressure sensor resolution, bits [rec] (12-bit).
    """

    m: float = 1.039
    A1: float = 2.01e-4
    A2: float = 1.23e-4
    b: float = 30.0
    Vh: float = 2e-5
    beta: float = BETA_RIG
    rho: float = 900.0
    Ps: float = 3e6
    Pr: float = 1e5
    Ci: float = 5e-15 / 60000.0
    L: float = 0.1
    kq: float = 5.0 / 60000.0 / math.sqrt(35e5)
    wv: float = 887.364
    zv: float = 0.998
    dp_reg: float = 1e4
    Fc: float = 0.0
    v_coulomb: float = 1e-3
    F_load: float = 0.0
    pos_range: float = 0.1
    pos_bits: int = 16
    p_range: float = 4e6
    p_bits: int = 12

    @property
    def pos_lsb(self) -> float:
        """Position sensor LSB, m."""
        return self.pos_range / (2 ** self.pos_bits - 1)

    @property
    def p_lsb(self) -> float:
        """Pressure sensor LSB, Pa."""
        return self.p_range / (2 ** self.p_bits - 1)

    def hydraulic_frequency(self, xp: float | None = None) -> float:
        """Natural frequency of the oil columns with the load, rad/s (at mid stroke by default)."""
        x = self.L / 2 if xp is None else xp
        k = self.beta * (self.A1 ** 2 / (self.Vh + self.A1 * x)
                         + self.A2 ** 2 / (self.Vh + self.A2 * (self.L - x)))
        return math.sqrt(k / self.m)

    def spread(self, rng: UniformSource, fraction: float) -> "HydraulicParams":
        """A copy with each physical parameter scaled by ``1 + fraction * U(-1, 1)``.

        The supply and return pressures, the stroke, the regularisation zone and the
        sensors keep their values: they are set points and geometry the board knows,
        not uncertain plant properties.
        """
        if not 0.0 <= fraction < 1.0:
            raise ValueError(f"parameter spread fraction {fraction!r} outside [0, 1)")
        changes = {f.name: getattr(self, f.name) * (1.0 + fraction * rng.uniform(-1.0, 1.0))
                   for f in fields(self) if f.name not in _FIXED}
        return replace(self, **changes)


_FIXED = frozenset({"Ps", "Pr", "L", "dp_reg", "v_coulomb",
                    "pos_range", "pos_bits", "p_range", "p_bits"})

NOMINAL = HydraulicParams()
"""The nominal parameters: what the control laws know."""
