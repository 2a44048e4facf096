"""Scenario files: plant, controller, trajectory and run parameters in TOML.

A scenario either lists every key, or names a ``base`` scenario (a shipped name such as
``paper-constant``, or a path relative to the file) and overrides some keys. Units are part of the
key names (``_m``, ``_pa``, ``_hz`` ...). The file is validated strictly: an unknown key, a wrong type,
a missing value or a physically impossible value is rejected with a message that names the file,
the key and the problem.
"""

from __future__ import annotations

import difflib
import itertools
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from firmware_sim.control_law import ControllerParams, PidGains
from firmware_sim.laws import LAW_NAMES
from firmware_sim.model import NominalModel
from firmware_sim.reference import ConstantTrajectory, SineTrajectory

from .errors import ScenarioError
from .plant.params import PlantParams
from .plant.sensors import SensorChannel, SensorModel
from .plant.supply import ConstantSupply, SinusoidalSupply

Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]


class _Section(BaseModel):
    # allow_inf_nan=False: every number must be finite (an inf rate or a nan amplitude is refused)
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


class PlantSection(_Section):
    fluid_density_kg_m3: Positive
    discharge_coefficient: Annotated[float, Field(gt=0, le=1)]
    orifice_area_gradient_m: Positive
    piston_area_m2: Positive
    leakage_coefficient_m3_s_pa: NonNegative
    bulk_modulus_pa: Positive
    total_volume_m3: Positive
    total_mass_kg: Positive
    viscous_damping_n_s_m: NonNegative
    load_stiffness_n_m: NonNegative
    valve_gain_m_v: Positive
    dead_zone_left_v: float
    dead_zone_right_v: float

    @model_validator(mode="after")
    def _dead_zone_ordered(self) -> PlantSection:
        if not self.dead_zone_left_v < self.dead_zone_right_v:
            raise ValueError(
                f"dead_zone_left_v ({self.dead_zone_left_v}) must be below dead_zone_right_v "
                f"({self.dead_zone_right_v})")
        return self


class SupplySection(_Section):
    profile: Literal["constant", "sinusoidal"]
    pressure_pa: Positive  # nominal P_s (the mean for "sinusoidal")
    amplitude: Annotated[float, Field(ge=0, lt=1)] = 0.0  # relative, sinusoidal only
    angular_frequency_rad_s: NonNegative = 1.0  # sinusoidal only

    @model_validator(mode="after")
    def _amplitude_only_when_varying(self) -> SupplySection:
        if self.profile == "constant" and self.amplitude != 0.0:
            raise ValueError("amplitude is only meaningful for profile = \"sinusoidal\"")
        return self


_PID = PidGains()
LawName = Literal[LAW_NAMES]  # type: ignore[valid-type]


class PidSection(_Section):
    """The ``pid`` law's gains; the defaults are the tuning for the nominal plant (docs/simulation.md)."""

    kp_v_m: NonNegative = _PID.kp_v_m
    ki_v_m_s: NonNegative = _PID.ki_v_m_s
    kd_v_s_m: NonNegative = _PID.kd_v_s_m
    kv_v_s_m: NonNegative = _PID.kv_v_s_m
    ka_v_s2_m: NonNegative = _PID.ka_v_s2_m
    integral_limit_v: NonNegative = _PID.integral_limit_v


class NominalSection(_Section):
    """The firmware's catalogue values, where they differ from the plant's (default: the same)."""

    fluid_density_kg_m3: Positive | None = None
    discharge_coefficient: Annotated[float, Field(gt=0, le=1)] | None = None
    orifice_area_gradient_m: Positive | None = None
    piston_area_m2: Positive | None = None
    leakage_coefficient_m3_s_pa: NonNegative | None = None
    bulk_modulus_pa: Positive | None = None
    total_volume_m3: Positive | None = None
    total_mass_kg: Positive | None = None
    viscous_damping_n_s_m: NonNegative | None = None
    load_stiffness_n_m: NonNegative | None = None
    valve_gain_m_v: Positive | None = None


class ControllerSection(_Section):
    lambda_rad_s: Positive
    kappa: Positive
    phi: Positive
    fuzzy_centres_v: Annotated[list[float], Field(min_length=2)]
    u_limit_v: Positive
    law: LawName = "fuzzy"
    pid: PidSection = PidSection()
    nominal: NominalSection = NominalSection()
    # The firmware's nominal supply pressure; None means the plant's nominal supply pressure.
    nominal_supply_pressure_pa: Positive | None = None

    @model_validator(mode="after")
    def _centres_increasing(self) -> ControllerSection:
        c = self.fuzzy_centres_v
        if any(b <= a for a, b in itertools.pairwise(c)):
            raise ValueError(f"fuzzy_centres_v must be strictly increasing, got {c}")
        return self


class TrajectorySection(_Section):
    kind: Literal["sine", "constant"]
    amplitude_m: float = 0.5
    angular_frequency_rad_s: Positive = 0.1
    phase_rad: float = 0.0
    offset_m: float = 0.0
    position_m: float = 0.0  # constant only


class RunSection(_Section):
    duration_s: Positive
    plant_rate_hz: Positive
    control_rate_hz: Positive

    @model_validator(mode="after")
    def _rates_commensurate(self) -> RunSection:
        ratio = self.plant_rate_hz / self.control_rate_hz
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(
                f"plant_rate_hz ({self.plant_rate_hz}) must be a whole multiple of control_rate_hz "
                f"({self.control_rate_hz}): the command is held over whole plant steps")
        return self


class ChannelSection(_Section):
    """One sensor signal: reading = quantise(lag(true) + bias + noise), in the signal's unit."""

    noise_sd: NonNegative = 0.0  # Gaussian, seeded
    bias: float = 0.0
    resolution: NonNegative = 0.0  # quantisation step; 0 = continuous
    lag_s: NonNegative = 0.0  # first-order lag time constant; 0 = none


class SensorsSection(_Section):
    """The plant's sensor model, per signal; the default is ideal (the paper's)."""

    seed: Annotated[int, Field(ge=0, lt=2**63)] = 0
    x: ChannelSection = ChannelSection()
    x_dot: ChannelSection = ChannelSection()
    x_ddot: ChannelSection = ChannelSection()


class InitialSection(_Section):
    x_m: float = 0.0
    x_dot_m_s: float = 0.0
    load_pressure_pa: float = 0.0


class ScenarioFile(_Section):
    description: str = ""
    plant: PlantSection
    supply: SupplySection
    controller: ControllerSection
    trajectory: TrajectorySection
    run: RunSection
    initial: InitialSection = InitialSection()
    sensors: SensorsSection = SensorsSection()

    @model_validator(mode="after")
    def _initial_pressure_possible(self) -> ScenarioFile:
        if abs(self.initial.load_pressure_pa) >= self.supply.pressure_pa:
            raise ValueError("initial.load_pressure_pa must be smaller in magnitude than supply.pressure_pa")
        return self


@dataclass(frozen=True)
class Scenario:
    """A validated scenario, turned into the objects the plant and the firmware use."""

    name: str
    source: str
    spec: ScenarioFile

    @property
    def plant_params(self) -> PlantParams:
        return PlantParams(supply_pressure_pa=self.spec.supply.pressure_pa, **self.spec.plant.model_dump())

    def supply_profile(self):
        s = self.spec.supply
        if s.profile == "constant":
            return ConstantSupply(s.pressure_pa)
        return SinusoidalSupply(s.pressure_pa, s.amplitude, s.angular_frequency_rad_s)

    def trajectory(self):
        t = self.spec.trajectory
        if t.kind == "constant":
            return ConstantTrajectory(t.position_m)
        return SineTrajectory(t.amplitude_m, t.angular_frequency_rad_s, t.phase_rad, t.offset_m)

    def controller_params(self, law: str | None = None) -> ControllerParams:
        """What the firmware knows: the nominal model (catalogue values, nominal P_s), never the
        dead-zone, except for the ``inverse`` law, the upper bound that is given it. ``law``
        overrides the scenario's."""
        c = self.spec.controller
        law = c.law if law is None else law
        if law not in LAW_NAMES:
            raise ScenarioError(f"unknown law {law!r}: choose one of {', '.join(LAW_NAMES)}")
        plant = self.spec.plant.model_dump()
        dead_zone = (plant.pop("dead_zone_left_v"), plant.pop("dead_zone_right_v"))
        plant.update({k: v for k, v in c.nominal.model_dump().items() if v is not None})
        ps = c.nominal_supply_pressure_pa or self.spec.supply.pressure_pa
        return ControllerParams(
            model=NominalModel.from_physical(supply_pressure_pa=ps, **plant),
            lambda_rad_s=c.lambda_rad_s,
            kappa=c.kappa,
            phi=c.phi,
            centres_v=tuple(c.fuzzy_centres_v),
            sample_period_s=1.0 / self.spec.run.control_rate_hz,
            u_limit_v=c.u_limit_v,
            law=law,
            dead_zone_v=dead_zone if law == "inverse" else None,
            pid=PidGains(**c.pid.model_dump()),
        )

    def sensor_model(self) -> SensorModel | None:
        """The plant's sensors, or None when they are ideal."""
        s = self.spec.sensors
        channels = tuple(SensorChannel(**getattr(s, k).model_dump()) for k in ("x", "x_dot", "x_ddot"))
        model = SensorModel(channels, s.seed)
        return None if model.ideal else model

    @property
    def plant_dt(self) -> float:
        return 1.0 / self.spec.run.plant_rate_hz

    @property
    def control_dt(self) -> float:
        return 1.0 / self.spec.run.control_rate_hz

    @property
    def steps_per_control(self) -> int:
        return round(self.spec.run.plant_rate_hz / self.spec.run.control_rate_hz)


def shipped_scenarios() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("hil.scenarios").iterdir() if p.name.endswith(".toml"))


def _shipped_path(name: str) -> Path | None:
    p = resources.files("hil.scenarios") / f"{name}.toml"
    return Path(str(p)) if p.is_file() else None


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ScenarioError(f"{path}: no such scenario file") from None
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None


def _merge(base: dict, override: dict) -> dict:
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _resolve(ref: str, relative_to: Path | None) -> Path:
    shipped = _shipped_path(ref)
    if shipped is not None:
        return shipped
    path = Path(ref)
    if relative_to is not None and not path.is_absolute():
        path = relative_to.parent / path
    if path.suffix != ".toml" and not path.exists():
        names = shipped_scenarios()
        raise ScenarioError(f"unknown scenario {ref!r}{_did_you_mean(ref, names)}: give a .toml path or one of: "
                            f"{', '.join(names)}")
    return path


def _did_you_mean(word: str, choices) -> str:
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _load_raw(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    if path.resolve() in seen:
        raise ScenarioError(f"{path}: base scenarios form a cycle")
    data = _read_toml(path)
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ScenarioError(f"{path}: base: must be a scenario name or path (a string), got {base!r}")
    try:
        base_path = _resolve(base, path)
        return _merge(_load_raw(base_path, seen + (path.resolve(),)), data)
    except ScenarioError as exc:
        if str(exc).startswith(f"{path}: "):
            raise
        raise ScenarioError(f"{path}: base: {exc}") from None


def _known_keys(loc: tuple) -> list[str]:
    """The keys allowed where ``loc`` points (its parent section's fields)."""
    model = ScenarioFile
    for part in loc[:-1]:
        field = getattr(model, "model_fields", {}).get(part)
        model = field.annotation if field is not None else None
        if not isinstance(model, type):
            return []
    return list(getattr(model, "model_fields", {}))


def _describe(err: dict) -> str:
    loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
    kind = err["type"]
    if kind == "extra_forbidden":
        return f"{loc}: unknown key{_did_you_mean(str(err['loc'][-1]), _known_keys(err['loc']))}"
    if kind == "finite_number":
        return f"{loc}: must be a finite number (got {err['input']!r})"
    if kind == "missing":
        return f"{loc}: missing value"
    msg = err["msg"].removeprefix("Value error, ")
    if kind == "value_error" or "input" not in err or isinstance(err["input"], dict):
        return f"{loc}: {msg}"
    return f"{loc}: {msg} (got {err['input']!r})"


def load_scenario(ref: str) -> Scenario:
    """Load a shipped scenario by name, or a TOML file by path."""
    path = _resolve(ref, None)
    raw = _load_raw(path)
    try:
        spec = ScenarioFile.model_validate(raw)
    except ValidationError as exc:
        problems = "; ".join(_describe(e) for e in exc.errors())
        raise ScenarioError(f"{path}: {problems}") from None
    return Scenario(name=path.stem, source=str(path), spec=spec)
