"""The plant's sensors: what x, x' and x'' look like to the controller.

Per signal, the reading at plant step k is

    reading = quantise(lag(true) + bias + noise_k)

with a first-order lag (time constant ``lag_s``, discretised exactly at the plant step, starting
settled on the first true value), a fixed bias, Gaussian noise of ``noise_sd`` and a quantisation
step ``resolution`` (0: none). The default model is ideal and costs nothing.

The noise is counter-based: the draw for (seed, step, signal) is a hash of the three, not the next
number of a stateful generator. The scalar plant and the batch simulator get the same noise for the
same run, whatever the batch, the chunk or the worker, and the formulas are the same code
(:func:`gaussian` works on Python ints and on numpy uint64 arrays alike).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MASK = (1 << 64) - 1
SIGNALS = ("x", "x_dot", "x_ddot")


def _mix(z):
    """The splitmix64 finaliser; ``z`` a Python int in [0, 2^64) or a numpy uint64 array."""
    if isinstance(z, int):
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
        return z ^ (z >> 31)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def _key(seed, step: int, lane: int):
    """The hash input of one draw: a seed (int, or uint64 array of one seed per run) and a lane."""
    offset = (step * 0xD1B54A32D192ED03 + lane * 0x8CB92BA72F3D8DD7) & MASK
    if isinstance(seed, int):
        return _mix((seed * 0x9E3779B97F4A7C15 + offset) & MASK)
    return _mix(seed * np.uint64(0x9E3779B97F4A7C15) + np.uint64(offset))


def gaussian(seed, step: int, signal: int):
    """A standard normal draw for (seed, plant step, signal index), by Box-Muller on two hashes."""
    h1, h2 = _key(seed, step, 2 * signal), _key(seed, step, 2 * signal + 1)
    scale = 2.0 ** -53
    if isinstance(seed, int):
        u1 = ((h1 >> 11) + 1) * scale  # (0, 1]: the log is finite
        u2 = (h2 >> 11) * scale
        return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)
    u1 = ((h1 >> np.uint64(11)) + np.uint64(1)).astype(np.float64) * scale
    u2 = (h2 >> np.uint64(11)).astype(np.float64) * scale
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


def lag_factor(lag_s: float, dt: float) -> float:
    """The filter's step: y += alpha (true - y), exact for a first-order lag held over dt."""
    return 1.0 if lag_s == 0.0 else -math.expm1(-dt / lag_s)


def quantise(y, resolution: float):
    if isinstance(y, float):
        return math.floor(y / resolution + 0.5) * resolution
    return np.floor(y / resolution + 0.5) * resolution


@dataclass(frozen=True)
class SensorChannel:
    noise_sd: float = 0.0
    bias: float = 0.0
    resolution: float = 0.0
    lag_s: float = 0.0

    @property
    def ideal(self) -> bool:
        return self.noise_sd == 0.0 and self.bias == 0.0 and self.resolution == 0.0 and self.lag_s == 0.0


@dataclass(frozen=True)
class SensorModel:
    channels: tuple[SensorChannel, SensorChannel, SensorChannel]  # x, x', x''
    seed: int = 0

    @property
    def ideal(self) -> bool:
        return all(c.ideal for c in self.channels)

    def reader(self, dt: float) -> SensorReader:
        return SensorReader(self, dt)


class SensorReader:
    """The sensors of one running plant: call :meth:`read` at every plant step, in order."""

    def __init__(self, model: SensorModel, dt: float) -> None:
        self.model = model
        self.alpha = tuple(lag_factor(c.lag_s, dt) for c in model.channels)
        self._lagged: list[float] | None = None

    def read(self, step: int, true: tuple[float, float, float]) -> tuple[float, float, float]:
        """The readings at plant step ``step`` given the true (x, x', x'') there."""
        if self._lagged is None:
            self._lagged = list(true)  # settled on the first value
        lagged = self._lagged
        out = []
        seed = self.model.seed
        for i, c in enumerate(self.model.channels):
            lagged[i] += self.alpha[i] * (true[i] - lagged[i])
            y = lagged[i] + c.bias
            if c.noise_sd != 0.0:
                y += c.noise_sd * gaussian(seed, step, i)
            if c.resolution != 0.0:
                y = quantise(y, c.resolution)
            out.append(y)
        return out[0], out[1], out[2]
