"""Trace replay: the re-simulation workflow of HIL rigs.

A CAN trace (BLF, ASC, candump log: whatever ``can.LogReader`` reads) of a run holds the plant's
PlantSensors frames and the controller's ValveCommand frames. :func:`replay_trace` feeds the
samples the recorded controller used (each command names its sample by the E2E counter it echoes)
to a fresh firmware, open loop, in their order, and compares each command the firmware produces
with the recorded one, both as the plant decodes them (the DBC's quantisation).

Timing: ``lockstep`` gives sample k the reference time k T, as a lockstep controller does; a
lockstep trace replayed with the same scenario and law then matches exactly. ``recorded`` gives
each sample its time in the trace from the first, as a real-time controller takes it from the
receive timestamps; ``auto`` chooses lockstep when every sample was answered once, in order.

:func:`play_to_bus` plays a trace onto a bus with its original timing, as ``can.player`` does.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import can

from firmware_sim.app import FirmwareApp, FirmwareConfig

from .bus.codec import Codec, load_database
from .bus.quantities import (
    COMMAND,
    SENSORS,
    command_answers,
    command_signals,
    command_voltage,
    sample_counter,
    sensor_values,
)
from .errors import HilError

TIMINGS = ("auto", "lockstep", "recorded")
PLANT = "Plant"  # the DBC node whose frames --to-bus plays by default


@dataclass
class ReplayResult:
    timing: str
    samples: int  # PlantSensors frames in the trace
    commands: int  # ValveCommand frames in the trace
    compared: int
    first_divergence: dict | None = None  # {"index", "t_s", "recorded_v", "replayed_v", "sensor_counter"}
    max_difference_v: float = 0.0
    rejected: dict = field(default_factory=dict)  # frames of the trace the codecs refused, by reason

    @property
    def matches(self) -> bool:
        return self.first_divergence is None and self.compared > 0

    def as_dict(self) -> dict:
        return {"timing": self.timing, "samples": self.samples, "commands": self.commands,
                "compared": self.compared, "matches": self.matches, "first_divergence": self.first_divergence,
                "max_difference_v": self.max_difference_v, "rejected": self.rejected}


def read_trace(path: Path) -> list[can.Message]:
    if not path.is_file():
        raise HilError(f"{path}: no such trace file")
    try:
        with can.LogReader(str(path)) as reader:
            return list(reader)
    except (ValueError, OSError) as exc:  # an unknown suffix, or a file the reader cannot parse
        raise HilError(f"{path}: cannot read the trace: {exc}") from None


def _pairs(trace: list[can.Message], db) -> tuple[list, list, dict]:
    """The decoded samples (message, signals) and commands (message, signals), and the rejections."""
    as_controller, as_plant = Codec("Controller", db=db), Codec("Plant", db=db)
    sensors_id, command_id = as_plant.frame_id(SENSORS), as_plant.frame_id(COMMAND)
    samples, commands = [], []
    for msg in trace:
        if msg.arbitration_id == sensors_id and not msg.is_extended_id:
            d = as_controller.decode(msg)
            if d is not None:
                samples.append((msg, d[1]))
        elif msg.arbitration_id == command_id and not msg.is_extended_id:
            d = as_plant.decode(msg)
            if d is not None:
                commands.append((msg, d[1]))
    rejected = {k: v for k, v in {**as_controller.stats.as_dict(), **as_plant.stats.as_dict()}.items()
                if v and k not in ("tx_sent", "own_frame") and not k.startswith("rx")}
    return samples, commands, rejected


def _answered(samples: list, commands: list) -> list[tuple[int, tuple]]:
    """Each recorded command with the index of the sample it echoes: the newest sample with that
    counter received before it."""
    out, j, last_with = [], 0, {}
    for cmd in commands:
        while j < len(samples) and samples[j][0].timestamp <= cmd[0].timestamp:
            last_with[sample_counter(samples[j][1])] = j
            j += 1
        i = last_with.get(command_answers(cmd[1]))
        if i is not None:
            out.append((i, cmd))
    return out


def replay_trace(path: Path, scenario, law: str | None = None, timing: str = "auto",
                 dbc: Path | None = None, tolerance_v: float = 0.0) -> ReplayResult:
    if timing not in TIMINGS:
        raise HilError(f"unknown timing {timing!r}: choose one of {', '.join(TIMINGS)}")
    db = load_database(dbc)
    samples, commands, rejected = _pairs(read_trace(path), db)
    if not samples or not commands:
        raise HilError(f"{path}: the trace holds {len(samples)} valid PlantSensors and {len(commands)} valid "
                       "ValveCommand frames: a replay needs both")
    answered = _answered(samples, commands)
    if timing == "auto":
        used = [i for i, _ in answered]
        timing = "lockstep" if used == list(range(len(used))) and len(used) >= len(samples) - 1 else "recorded"
    app = FirmwareApp(FirmwareConfig(params=scenario.controller_params(law), trajectory=scenario.trajectory()))
    encoder, decoder = Codec("Controller", db=db), Codec("Plant", db=db)
    T = scenario.control_dt
    t0 = samples[answered[0][0]][0].timestamp if answered else 0.0
    result = ReplayResult(timing, len(samples), len(commands), 0, rejected=rejected)
    for n, (i, (_, cmd)) in enumerate(answered):
        smsg, sig = samples[i]
        t = i * T if timing == "lockstep" else smsg.timestamp - t0
        app.on_sensors(*sensor_values(sig), sample_counter(sig), t)
        out = app.update(t)
        frame = encoder.encode(COMMAND, command_signals(out.u, out.sensor_counter))
        decoder.reset_sequence()
        replayed = command_voltage(decoder.decode(frame)[1]) if frame is not None else math.nan
        diff = abs(replayed - command_voltage(cmd))
        result.compared += 1
        result.max_difference_v = max(result.max_difference_v, diff)
        if result.first_divergence is None and not diff <= tolerance_v:
            result.first_divergence = {"index": n, "t_s": t, "recorded_v": command_voltage(cmd),
                                       "replayed_v": replayed, "sensor_counter": command_answers(cmd)}
    return result


def play_to_bus(path: Path, bus: can.BusABC, sender: str | None = PLANT,
                dbc: Path | None = None, sleep=time.sleep, clock=time.perf_counter) -> int:
    """Send the trace's frames of the messages ``sender`` sends in the DBC (all frames with None)
    at their recorded spacing; the count sent."""
    db = load_database(dbc)
    ids = None if sender is None else {m.frame_id for m in db.messages if sender in m.senders}
    trace = [m for m in read_trace(path) if ids is None or (m.arbitration_id in ids and not m.is_extended_id)]
    if not trace:
        return 0
    start, first = clock(), trace[0].timestamp
    for msg in trace:
        delay = (msg.timestamp - first) - (clock() - start)
        if delay > 0:
            sleep(delay)
        bus.send(can.Message(arbitration_id=msg.arbitration_id, data=msg.data, is_extended_id=msg.is_extended_id,
                             dlc=msg.dlc))
    return len(trace)
