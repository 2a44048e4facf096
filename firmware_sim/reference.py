"""Reference trajectories x_d(t) with their first three derivatives, from one place.

A trajectory is an object with ``sample(t) -> (x_d, x_d', x_d'', x_d''')`` and a ``period_s``
(the time over which it repeats, or None). The controller needs x_d''' for the equivalent control,
so each trajectory gives its derivatives analytically rather than by finite differences.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class SineTrajectory:
    """x_d = A sin(omega t + phase) + offset; the paper uses A = 0.5 m, omega = 0.1 rad/s."""

    amplitude_m: float = 0.5
    angular_frequency_rad_s: float = 0.1
    phase_rad: float = 0.0
    offset_m: float = 0.0

    @property
    def period_s(self) -> float:
        return 2.0 * math.pi / self.angular_frequency_rad_s

    def sample(self, t: float) -> tuple[float, float, float, float]:
        a, w = self.amplitude_m, self.angular_frequency_rad_s
        s = math.sin(w * t + self.phase_rad)
        c = math.cos(w * t + self.phase_rad)
        return self.offset_m + a * s, a * w * c, -a * w * w * s, -a * w * w * w * c


@dataclass(frozen=True)
class ConstantTrajectory:
    """Hold a fixed position: a regulation test."""

    position_m: float = 0.0

    @property
    def period_s(self) -> None:
        return None

    def sample(self, t: float) -> tuple[float, float, float, float]:
        return self.position_m, 0.0, 0.0, 0.0
