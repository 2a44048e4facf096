"""Supply-pressure profiles P_s(t).

A profile is any callable ``t -> P_s`` in Pa. The two the paper uses are provided; a scenario
chooses one (:meth:`hil.scenario.Scenario.supply_profile`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ConstantSupply:
    pressure_pa: float

    def __call__(self, t: float) -> float:
        return self.pressure_pa


@dataclass(frozen=True)
class SinusoidalSupply:
    """P_s(t) = P_0 (1 + amplitude sin(omega t)): the paper's +-20 % variation with t in seconds."""

    pressure_pa: float
    amplitude: float = 0.2
    angular_frequency_rad_s: float = 1.0

    def __call__(self, t: float) -> float:
        return self.pressure_pa * (1.0 + self.amplitude * math.sin(self.angular_frequency_rad_s * t))
