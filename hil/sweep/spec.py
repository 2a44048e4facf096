"""Sweep specs: which scenario, which laws, which keys to vary and how, in TOML.

    base = "paper-constant"            # a shipped scenario or a path (relative to this file)
    laws = ["fuzzy", "pid"]
    duration_s = 130.0                 # optional: the base scenario's run.duration_s otherwise

    [grid]                             # the cartesian product of the lists
    "plant.dead_zone_left_v" = [-2.0, -1.5, -1.1]

    [random]                           # `runs` draws, the same for the same seed on any workers
    runs = 1000
    seed = 1
    "plant.total_mass_kg" = { percent = 20 }                    # uniform, +-20 % around the base
    "plant.dead_zone_right_v" = { uniform = [0.45, 1.35] }
    "supply.pressure_pa" = { normal = [7e6, 0.7e6], clip = [5e6, 9e6] }

With both tables, every grid point gets the random draws. The keys are dotted scenario keys; each
run's scenario is validated as a scenario file is, and a value it refuses is reported with the
sweep file, the run and the key. The firmware's nominal model stays at the base's values when a
plant key is swept (its catalogue does not change with the plant). Unless ``sensors.seed`` is
swept, run i's sensor noise is seeded with ``seed + i``, the same for every law: the laws are
compared on the same noise.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from firmware_sim.laws import LAW_NAMES

from ..errors import HilError
from ..scenario import Scenario, ScenarioFile, _describe, _load_raw, _resolve

TOP_KEYS = {"description", "base", "laws", "duration_s", "grid", "random"}
DISTRIBUTIONS = {"uniform", "normal", "percent"}


class SweepError(HilError):
    """A sweep spec is missing, malformed, or asks for an impossible scenario."""


@dataclass(frozen=True)
class Draw:
    kind: str  # uniform | normal | percent
    a: float
    b: float = 0.0
    clip: tuple[float, float] | None = None


@dataclass(frozen=True)
class SweepSpec:
    path: Path
    name: str
    description: str
    base_raw: dict
    base_name: str
    laws: tuple[str, ...]
    duration_s: float | None
    grid: dict[str, list[float]]
    random: dict[str, Draw]
    runs: int  # random draws per grid point (1 without a [random] table)
    seed: int

    @property
    def keys(self) -> list[str]:
        return list(self.grid) + [k for k in self.random if k not in self.grid]


def shipped_sweeps() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("hil.sweeps").iterdir() if p.name.endswith(".toml"))


def _number(path, key, value) -> float | int:
    """A finite number, kept as given (an int stays an int: a seed is one)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SweepError(f"{path}: {key}: must be a finite number, got {value!r}")
    return value


def _draw(path, key, value) -> Draw:
    if not isinstance(value, dict):
        raise SweepError(f"{path}: random.{key}: give a distribution table, e.g. {{ uniform = [low, high] }}, "
                         f"{{ normal = [mean, sd] }} or {{ percent = 20 }}; got {value!r}")
    kinds = set(value) & DISTRIBUTIONS
    unknown = set(value) - DISTRIBUTIONS - {"clip"}
    if unknown or len(kinds) != 1:
        raise SweepError(f"{path}: random.{key}: unknown or missing distribution {sorted(unknown or value)}: "
                         f"use exactly one of uniform, normal, percent (and optionally clip)")
    kind = kinds.pop()
    clip = None
    if "clip" in value:
        c = value["clip"]
        if not isinstance(c, list) or len(c) != 2:
            raise SweepError(f"{path}: random.{key}.clip: must be [low, high]")
        clip = (float(_number(path, f"random.{key}.clip", c[0])), float(_number(path, f"random.{key}.clip", c[1])))
        if not clip[0] < clip[1]:
            raise SweepError(f"{path}: random.{key}.clip: low must be below high, got {c}")
    if kind == "percent":
        pct = _number(path, f"random.{key}.percent", value["percent"])
        if not 0 < pct < 100:
            raise SweepError(f"{path}: random.{key}.percent: must be between 0 and 100, got {pct:g}")
        return Draw(kind, float(pct), clip=clip)
    pair = value[kind]
    if not isinstance(pair, list) or len(pair) != 2:
        pair_of = "low, high" if kind == "uniform" else "mean, sd"
        raise SweepError(f"{path}: random.{key}.{kind}: must be a pair [{pair_of}]")
    a, b = (_number(path, f"random.{key}.{kind}", x) for x in pair)
    if kind == "uniform" and not a < b:
        raise SweepError(f"{path}: random.{key}.uniform: low must be below high, got {pair}")
    if kind == "normal" and not b > 0:
        raise SweepError(f"{path}: random.{key}.normal: the sd must be positive, got {b:g}")
    return Draw(kind, float(a), float(b), clip)


def _base_value(raw: dict, key: str):
    node = raw
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def _check_key(path, key: str, where: str) -> None:
    """A dotted key must name a scenario value (not a table)."""
    parts = key.split(".")
    model = ScenarioFile
    for i, part in enumerate(parts):
        fields = getattr(model, "model_fields", None)
        if fields is None or part not in fields:
            known = ", ".join(sorted(fields)) if fields else "(none: a value has no keys)"
            raise SweepError(f"{path}: {where}.{key}: {'.'.join(parts[:i + 1])} is not a scenario key "
                             f"(known here: {known})")
        annotation = fields[part].annotation
        model = annotation if isinstance(annotation, type) else None
    if model is not None and hasattr(model, "model_fields"):
        raise SweepError(f"{path}: {where}.{key}: names a table, not a value")


def load_sweep(ref: str) -> SweepSpec:
    shipped = resources.files("hil.sweeps") / f"{ref}.toml"
    path = Path(str(shipped)) if shipped.is_file() else Path(ref)
    if not path.is_file():
        names = ", ".join(shipped_sweeps())
        raise SweepError(f"{ref}: no such sweep spec: give a .toml path or one of: {names}")
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as exc:
        raise SweepError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{path}: not valid TOML: {exc}") from None
    unknown = set(data) - TOP_KEYS
    if unknown:
        raise SweepError(f"{path}: unknown key(s) {', '.join(sorted(unknown))}: "
                         f"a sweep has {', '.join(sorted(TOP_KEYS))}")
    base = data.get("base", "paper-constant")
    if not isinstance(base, str):
        raise SweepError(f"{path}: base: must be a scenario name or path (a string), got {base!r}")
    try:
        base_raw = _load_raw(_resolve(base, path))
    except HilError as exc:
        raise SweepError(f"{path}: base: {exc}") from None
    laws = data.get("laws", ["fuzzy"])
    if not isinstance(laws, list) or not laws or any(law not in LAW_NAMES for law in laws):
        raise SweepError(f"{path}: laws: must be a list of {', '.join(LAW_NAMES)}, got {laws!r}")
    duration = data.get("duration_s")
    if duration is not None and not _number(path, "duration_s", duration) > 0:
        raise SweepError(f"{path}: duration_s: must be positive, got {duration!r}")
    grid_raw = data.get("grid", {})
    random_raw = dict(data.get("random", {}))
    if not isinstance(grid_raw, dict) or not isinstance(data.get("random", {}), dict):
        raise SweepError(f"{path}: grid and random must be tables")
    grid = {}
    for key, values in grid_raw.items():
        _check_key(path, key, "grid")
        if not isinstance(values, list) or not values:
            raise SweepError(f"{path}: grid.{key}: must be a non-empty list of values, got {values!r}")
        grid[key] = [v if isinstance(v, str | bool) else _number(path, f"grid.{key}", v) for v in values]
    runs, seed = 1, 0
    rand = {}
    if random_raw:
        runs = random_raw.pop("runs", None)
        seed = random_raw.pop("seed", 0)
        if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
            raise SweepError(f"{path}: random.runs: must be a whole number of draws >= 1, got {runs!r}")
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
            raise SweepError(f"{path}: random.seed: must be a whole number >= 0, got {seed!r}")
        for key, value in random_raw.items():
            _check_key(path, key, "random")
            if key in grid:
                raise SweepError(f"{path}: random.{key}: also in [grid]: vary a key one way")
            d = _draw(path, key, value)
            if d.kind == "percent" and not isinstance(_base_value(base_raw, key), int | float):
                raise SweepError(f"{path}: random.{key}: percent needs a number in the base scenario")
            rand[key] = d
    if not grid and not rand:
        raise SweepError(f"{path}: nothing to sweep: give a [grid] or a [random] table")
    return SweepSpec(path, path.stem, str(data.get("description", "")), base_raw, base, tuple(laws),
                     None if duration is None else float(duration), grid, rand, runs, seed)


def draw_values(spec: SweepSpec) -> list[dict[str, float]]:
    """The swept values of every run, in order: the grid points (the last key fastest), each with
    its random draws. Drawn here, once, from the seed: the workers only run them."""
    points = [dict(zip(spec.grid, combo, strict=True)) for combo in itertools.product(*spec.grid.values())] or [{}]
    rng = np.random.default_rng(spec.seed)
    out = []
    for point in points:
        draws = {}
        for key, d in spec.random.items():
            if d.kind == "uniform":
                x = rng.uniform(d.a, d.b, spec.runs)
            elif d.kind == "normal":
                x = rng.normal(d.a, d.b, spec.runs)
            else:
                base = float(_base_value(spec.base_raw, key))
                x = base * (1.0 + rng.uniform(-d.a, d.a, spec.runs) / 100.0)
            if d.clip is not None:
                x = np.clip(x, *d.clip)
            draws[key] = x
        for i in range(spec.runs if spec.random else 1):
            out.append({**point, **{k: float(v[i]) for k, v in draws.items()}})
    return out


def _set(raw: dict, key: str, value) -> dict:
    out = dict(raw)
    head, _, rest = key.partition(".")
    if rest:
        out[head] = _set(dict(out.get(head, {})), rest, value)
    else:
        out[head] = value
    return out


def _pin_nominal(spec: SweepSpec) -> dict:
    """The base with the firmware's nominal model pinned to the base's values for every swept plant
    key: a sweep of the plant varies the plant, not what the firmware believes of it."""
    raw = spec.base_raw
    keys = spec.keys
    for key in keys:
        head, _, name = key.partition(".")
        if head == "plant" and not name.startswith("dead_zone") and f"controller.nominal.{name}" not in keys:
            raw = _set(raw, f"controller.nominal.{name}", _base_value(spec.base_raw, key))
    if "supply.pressure_pa" in keys and _base_value(raw, "controller.nominal_supply_pressure_pa") is None:
        raw = _set(raw, "controller.nominal_supply_pressure_pa", _base_value(spec.base_raw,
                                                                             "supply.pressure_pa"))
    return raw


def run_scenarios(spec: SweepSpec, values: list[dict]) -> list[Scenario]:
    """Each run's validated scenario; the first impossible one is refused with its values."""
    scenarios = []
    sweeps_seed = "sensors.seed" in spec.keys
    base = _pin_nominal(spec)
    for i, point in enumerate(values):
        raw = base
        for key, value in point.items():
            raw = _set(raw, key, value)
        if not sweeps_seed:
            raw = _set(raw, "sensors.seed", (spec.seed + i) % 2**63)
        try:
            scenario_file = ScenarioFile.model_validate(raw)
        except ValidationError as exc:
            problems = "; ".join(_describe(e) for e in exc.errors())
            shown = ", ".join(f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v!r}" for k, v in point.items())
            raise SweepError(f"{spec.path}: run {i} ({shown}): {problems}") from None
        scenarios.append(Scenario(name=f"{spec.name}#{i}", source=str(spec.path), spec=scenario_file))
    return scenarios
