"""The fault matrix of ``hil faults``: each fault kind against the node or direction it applies to,
with the reaction the product must show, checked against what the run recorded.

Every case is a short ``hil demo`` (lockstep where the fault allows, else real time) with faults
from T = 2 s. A case passes when its expected reaction happened; its row also gives the reaction
time, whether the loop recovered, the frames rejected against those injected, and the tracking
error after the fault against a run without it (the plant's own x against x_d, at every plant step).
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_sim.app import NodeState

from .bus.codec import load_database
from .bus.config import BusConfig
from .bus.faults import parse_fault
from .demo import DemoOptions, run_demo
from .join import plant_tracking_rms, reference_at, reference_offset
from .scenario import Scenario

AT = 2.0  # every fault starts here (s)
WATCHDOG_S = 10e-3  # 4 control periods
T = 2.5e-3


@dataclass
class Outcome:
    """What a case's run left: both summaries, the plant's step log, what the process faults did."""

    plant: dict | None  # None: the plant was killed and left no summary
    controller: dict | None
    plant_log: dict | None  # the plant's step log
    process_faults: list[dict]
    trajectory: object

    def codec(self, node: str, reason: str) -> int:
        rep = self.plant if node == "plant" else self.controller
        return rep["bus"]["codec"][reason] if rep else 0

    def injected(self) -> int:
        faults = ((self.plant or {}).get("faults") or []) + ((self.controller or {}).get("faults") or [])
        return sum(f["injected"] for f in faults) or len([f for f in self.process_faults if f["done"]])

    def trips(self, t0: float, t1: float = math.inf) -> list[dict]:
        return [t for t in (self.plant or {}).get("watchdog_trips", []) if t0 <= t["t"] < t1]

    def states(self, node: str) -> list[tuple[float, str]]:
        rep = self.plant if node == "plant" else self.controller
        return [tuple(c) for c in rep["state_changes"]] if rep else []

    def first(self, node: str, state: str, after: float) -> float | None:
        return next((t for t, s in self.states(node) if s == state and t >= after - 1e-9), None)

    def running_at_end(self, node: str) -> bool:
        states = [s for _, s in self.states(node) if s != NodeState.Stopped.name]
        return bool(states) and states[-1] == NodeState.Running.name

    def offset_error_mm(self, t0: float, t1: float) -> float:
        """Mean x - x_d of the plant's record over [t0, t1), mm."""
        offset = reference_offset(self.plant, self.controller) if self.controller else 0.0
        t = self.plant_log["t"] - offset
        m = (t >= t0) & (t < t1)
        return 1e3 * float(np.mean(self.plant_log["x"][m] - reference_at(self.trajectory, t[m])))


@dataclass
class Verdict:
    ok: bool
    happened: str
    reaction_s: float | None = None
    recovered: bool | None = None
    rejected: int | None = None


@dataclass
class Case:
    name: str
    faults: list[str]
    expected: str
    judge: Callable[[Outcome], Verdict]
    lockstep: bool = False
    duration_s: float = 4.0
    after_s: float | None = 3.0  # the tracking error is compared from here on (None: not, the run changed course)
    results: dict = field(default_factory=dict)


def _trip_and_recovery(o: Outcome, t_end: float, rejected: int | None = None) -> Verdict:
    trips = o.trips(AT, t_end + WATCHDOG_S + 5e-3)
    if not trips:
        return Verdict(False, "no watchdog trip", rejected=rejected)
    t = trips[0]
    back = o.first("plant", NodeState.Running.name, trips[-1]["t"])
    ok = abs(t["since_last_command_ms"] - 10.0) < 1e-6 and back is not None and o.running_at_end("plant")
    return Verdict(ok, f"valve closed {t['since_last_command_ms']:.1f} ms after the last command, "
                       f"{len(trips)} trip(s), running again at {back if back is None else round(back, 4)} s",
                   t["t"] - AT, back is not None, rejected)


def _failsafe_and_recovery(o: Outcome, state: str, t_end: float | None) -> Verdict:
    t = o.first("controller", state, AT)
    if t is None:
        return Verdict(False, f"the controller never went {state}")
    back = o.first("controller", NodeState.Running.name, t) if t_end is not None else None
    ok = (t_end is None and not o.running_at_end("controller")) or (t_end is not None and back is not None
                                                                    and o.running_at_end("controller"))
    return Verdict(ok, f"{state} at {t:.4f} s" + (f", running again at {back:.4f} s" if back else ", to the end"),
                   t - AT, back is not None if t_end is not None else False)


def _exact_rejections(o: Outcome, node: str, reason: str) -> Verdict:
    n, injected = o.codec(node, reason), o.injected()
    ok = n == injected and injected > 0
    return Verdict(ok, f"{n} rejected as {reason} at the {node}, {injected} injected", None, True, n)


def _misses(o: Outcome, t0: float, t1: float) -> int:
    return sum(d["periods"] for d in o.plant["deadline_miss_details"] if t0 <= d["t_s"] < t1)


def _stall(o: Outcome, t0: float, t1: float, margin: float = 0.02) -> bool:
    """Whether a node's summary shows a stall around [t0, t1]: either kind, because a hypervisor that
    takes the CPU without accounting steal time looks like the loop's own work from inside."""
    spans = []
    for kind in ("host_stalls_s", "own_stalls_s"):
        spans += [tuple(x) for x in (o.plant or {}).get(kind, [])]
        spans += [(t - n * T, t) for t, n in (o.controller or {}).get(kind, [])]
    return any(a - margin <= t1 and t0 <= b + margin for a, b in spans)


def _unexcused_trips(o: Outcome, t0: float, t1: float) -> list[dict]:
    return [t for t in o.trips(t0, t1) if not _stall(o, t["t"] - t["since_last_command_ms"] * 1e-3, t["t"])]


def _applied_all_but(o: Outcome, dropped: int) -> tuple[bool, str]:
    """Every command sent was applied, but ``dropped``: the accounting, which no host noise changes."""
    sent, applied = o.controller["bus"]["sent"]["ValveCommand"], o.plant["commands"]
    return 0 <= sent - dropped - applied <= 2, f"{applied} of {sent} sent applied"  # 2: sent as the plant stopped


def _drop_every(o: Outcome) -> Verdict:
    # Each drop costs its own period only (E2E_MaxDeltaCounter 2: the next command is taken); the
    # misses also hold the host's own, so the check is the accounting, and no watchdog trip.
    injected = o.injected()
    ok, applied = _applied_all_but(o, injected)
    ok = ok and not _unexcused_trips(o, AT, 3.1)
    return Verdict(ok, f"{injected} dropped, {applied}, {_misses(o, AT, 3.1)} periods missed, no watchdog trip",
                   None, True)


def _delay(o: Outcome) -> Verdict:
    rec = o.plant_log
    m = (rec["command_t"] >= AT + 0.1) & (rec["command_t"] < 2.9)
    lat = rec["command_t"][m] - rec["command_t_sample"][m]
    p50 = float(np.median(lat)) if lat.size else math.nan
    ok = 2.0e-3 <= p50 <= 3.0e-3 and not _unexcused_trips(o, AT, 3.1)
    return Verdict(ok, f"latency p50 {p50 * 1e3:.2f} ms in the window (the physics sees the delay), no trip",
                   None, True)


def _corrupt_commands(o: Outcome) -> Verdict:
    """Every command sent was applied or rejected: a corrupt one never counts as applied. After two
    corrupt ones in a row the next good one is three counter steps on, a counter gap, rejected too."""
    v = _exact_rejections(o, "plant", "bad_crc")
    sent = o.controller["bus"]["sent"]["ValveCommand"]
    applied, gaps = o.plant["commands"], o.codec("plant", "counter_gap")
    ok = v.ok and 0 <= sent - v.rejected - gaps - applied <= 2  # the last ones sent as the plant stopped
    return Verdict(ok, v.happened + f"; of {sent} sent {applied} applied, {gaps} more rejected as counter gaps "
                                    "after two corrupt ones in a row", None, True, v.rejected)


def _no_failsafe(o: Outcome) -> Verdict:
    fs = o.first("controller", NodeState.FailSafe.name, AT)
    ok = (fs is None or _stall(o, fs - 4 * T - 0.005, fs)) and o.controller["stale_periods"] >= 1
    return Verdict(ok, f"{o.controller['stale_periods']} stale periods, "
                       + ("no fail-safe" if fs is None else f"fail-safe at {fs:.4f} s"), None, True)


def _offset(o: Outcome, base: Outcome | None, by_mm: float) -> Verdict:
    shift = o.offset_error_mm(3.0, 5.0) - (base.offset_error_mm(3.0, 5.0) if base else 0.0)
    onset = o.first("controller", NodeState.Fault.name, AT)  # the bias comes as a step: that the check may see, once
    later = [t for t, s in o.states("controller") if s == NodeState.Fault.name and t > AT + 0.05]
    ok = (onset is None or onset < AT + 0.05) and not later and o.running_at_end("controller") and \
        abs(shift + by_mm) <= 0.25 * abs(by_mm)
    seen = "its onset (a step) flagged once, then" if onset is not None else ""
    return Verdict(ok, f"{seen} not detected; the piston settled {shift:+.2f} mm further from x_d".strip(),
                   None if onset is None else onset - AT, True)


def _flood(o: Outcome) -> Verdict:
    n, injected = o.codec("controller", "unknown_id"), o.injected()
    misses = _misses(o, AT, 3.1)
    fs = o.first("controller", NodeState.FailSafe.name, AT)
    ok = (injected > 0 and n == injected and not _unexcused_trips(o, AT, 3.1)
          and (fs is None or _stall(o, fs - 4 * T - 0.005, fs))
          and o.running_at_end("plant") and o.running_at_end("controller"))
    return Verdict(ok, f"{n} counted as unknown IDs by the controller of {injected} sent; no watchdog trip, no "
                       f"fail-safe; {misses} periods missed in its second (the flood loads the nodes' CPU)",
                   None, True, n)


def _restart(o: Outcome, node: str) -> Verdict:
    other = "plant" if node == "controller" else "controller"
    gap = o.codec(other, "counter_gap")
    rejoined = o.running_at_end(other) and (o.plant["commands"] > 0)
    ok = gap >= 1 and rejoined
    return Verdict(ok, f"the {other} rejected {gap} frame(s) as counter gap and took the fresh {node} back",
                   None, rejoined, gap)


def cases() -> list[Case]:
    cmd, sens = "ValveCommand", "PlantSensors"
    return [
        Case("drop commands 100 ms", [f"drop:{cmd}@2-2.1"], "the plant holds, closes the valve 10 ms after the last "
             "command, and runs again when commands return", lambda o: _trip_and_recovery(o, 2.1)),
        Case("drop every 4th command", [f"drop:{cmd}:every=4@2-3"], "the plant holds the last command through each "
             "gap: one deadline miss per command dropped, no watchdog trip", _drop_every),
        Case("burst of 8 commands lost", [f"burst-drop:{cmd}:k=8@2"], "closes the valve 10 ms after the last "
             "command, runs again", lambda o: _trip_and_recovery(o, 2.02)),
        Case("commands 2 ms late", [f"delay:{cmd}:ms=2@2-3"], "each command takes effect 2 ms later: the latency "
             "rises by 2 ms, no watchdog trip", _delay),
        Case("commands reordered", [f"reorder:{cmd}@2-2.5"], "of each swapped pair the plant takes the newer "
             "(one counter step skipped) and rejects the older (counter gap): a command every 5 ms, no watchdog "
             "trip", _reorder),
        Case("commands duplicated", [f"duplicate:{cmd}@2-3"], "every duplicate is rejected as a counter repeat and "
             "changes nothing", lambda o: _exact_rejections(o, "plant", "counter_repeat"), lockstep=True),
        Case("command counter repeated", [f"repeat-counter:{cmd}@2-2.02"], "frames with a repeated E2E counter are "
             "rejected; the valve closes 10 ms after the last valid command, runs again",
             lambda o: _trip_and_recovery(o, 2.025, o.codec("plant", "counter_repeat"))),
        Case("commands corrupted", [f"corrupt:{cmd}:p=0.5@2-3"], "each corrupt frame is rejected (bad CRC) and "
             "counted, never applied", _corrupt_commands),
        Case("commands cut short", [f"bad-dlc:{cmd}:dlc=5@2-2.2"], "each short frame is rejected (bad length); the "
             "valve closes, runs again", lambda o: _trip_and_recovery(o, 2.2, o.codec("plant", "bad_length"))),
        Case("drop samples 100 ms", [f"drop:{sens}@2-2.1"], "the controller holds its last sample, goes fail-safe "
             "after 4 stale periods, runs again when samples return",
             lambda o: _failsafe_and_recovery(o, NodeState.FailSafe.name, 2.1)),
        Case("burst of 3 samples lost", [f"burst-drop:{sens}:k=3@2"], "the controller runs a period or two with the "
             "held sample, no fail-safe", _no_failsafe),
        Case("samples corrupted", [f"corrupt:{sens}:p=0.2@2-3"], "each corrupt frame is rejected (bad CRC) and "
             "counted", lambda o: _exact_rejections(o, "controller", "bad_crc")),
        Case("position stuck", ["stuck:Position@2-3"], "E2E cannot see it; the firmware's plausibility check (x "
             "against the integral of x') flags it within tens of ms: fail-safe output, running again after",
             lambda o: _failsafe_and_recovery(o, NodeState.Fault.name, 3.0), after_s=3.6),
        Case("position biased 5 mm", ["offset:Position:by=0.005@2-5"], "no check can see a constant bias (its "
             "onset, a step, at most once): the firmware tracks the biased signal and the piston settles 5 mm "
             "off x_d", None, lockstep=True, duration_s=5.0, after_s=None),
        Case("babbling node", ["flood:id=0x001,rate=2000@2-3"], "every flood frame is counted as an unknown ID; "
             "no watchdog trip, no fail-safe", _flood),
        Case("controller killed", ["kill:controller@2"], "the plant closes the valve 10 ms after the last command "
             "and keeps it closed", lambda o: _killed_controller(o), after_s=None),
        Case("plant killed", ["kill:plant@2"], "the controller goes fail-safe after 4 stale periods and stays",
             lambda o: _failsafe_and_recovery(o, NodeState.FailSafe.name, None), after_s=None),
        Case("controller stopped 100 ms", ["stop:controller@2:100"], "the plant closes the valve, runs again when "
             "the controller resumes", lambda o: _trip_and_recovery(o, 2.1)),
        Case("plant stopped 100 ms", ["stop:plant@2:100"], "the controller goes fail-safe while no sample comes, "
             "runs again", lambda o: _failsafe_and_recovery(o, NodeState.FailSafe.name, 2.1)),
        Case("controller restarted", ["restart:controller@2"], "the plant closes the valve, then takes the fresh "
             "controller back from its second frame (its first is a counter gap)",
             lambda o: _restart(o, "controller"), after_s=None),
        Case("plant restarted", ["restart:plant@2"], "the controller goes fail-safe, then takes the fresh plant's "
             "samples from its second frame (its first is a counter gap)", lambda o: _restart(o, "plant"),
             after_s=None),
    ]


def _reorder(o: Outcome) -> Verdict:
    gaps, injected = o.codec("plant", "counter_gap"), o.injected()
    ok, applied = _applied_all_but(o, gaps)
    ok = ok and gaps == injected and not _unexcused_trips(o, AT, 2.6)
    return Verdict(ok, f"{gaps} older frames rejected as counter gaps, {applied}, {_misses(o, AT, 2.6)} periods "
                       "missed, no watchdog trip", None, True, gaps)


def _killed_controller(o: Outcome) -> Verdict:
    trips = o.trips(AT)
    if not trips:
        return Verdict(False, "no watchdog trip")
    t = trips[0]
    ok = abs(t["since_last_command_ms"] - 10.0) < 1e-6 and len(trips) == 1 and not o.running_at_end("plant")
    return Verdict(ok, f"valve closed {t['since_last_command_ms']:.1f} ms after the last command, closed to the end",
                   t["t"] - AT, False)


def run_case(case: Case, scenario: Scenario, scenario_ref: str, bus: BusConfig,
             baseline: dict[bool, Outcome], dbc: Path | None = None) -> dict:
    """Run one case; its row of the matrix."""
    db = load_database(dbc)
    specs = [parse_fault(f, db) for f in case.faults]
    plant_args = [a for s in specs if s.sender == "Plant" for a in ("--fault", s.text)]
    controller_args = [a for s in specs if s.sender == "Controller" for a in ("--fault", s.text)]
    outcome, failures = _run(scenario, scenario_ref, bus, case.duration_s, case.lockstep, plant_args,
                             controller_args, [s for s in specs if s.is_process], dbc)
    row = {"case": case.name, "faults": case.faults, "mode": "lockstep" if case.lockstep else "real time",
           "expected": case.expected}
    if outcome is None:
        return {**row, "ok": False, "happened": "; ".join(failures) or "the run failed"}
    base = baseline.get(case.lockstep)
    if case.judge is None:  # the offset case compares with the run without it
        by = float(specs[0].params["by"]) * 1e3
        verdict = _offset(outcome, base, by)
    else:
        verdict = case.judge(outcome)
    rms = rms_base = None
    if case.after_s is not None and base is not None and outcome.plant is not None:
        span = (case.after_s, case.duration_s)
        rms = plant_tracking_rms(outcome.plant_log, _offset_of(outcome), outcome.trajectory, *span)
        rms_base = plant_tracking_rms(base.plant_log, _offset_of(base), base.trajectory, *span)
    return {**row, "ok": verdict.ok, "happened": verdict.happened, "reaction_s": verdict.reaction_s,
            "recovered": verdict.recovered, "rejected": verdict.rejected, "injected": outcome.injected(),
            "rms_after_mm": None if rms is None else 1e3 * rms,
            "rms_after_without_fault_mm": None if rms_base is None else 1e3 * rms_base}


def _offset_of(o: Outcome) -> float:
    return reference_offset(o.plant, o.controller) if o.controller and o.plant else 0.0


def _run(scenario, scenario_ref, bus, duration, lockstep, plant_args, controller_args, process, dbc=None):
    with tempfile.TemporaryDirectory(prefix="hil-faults-") as d:
        opts = DemoOptions(scenario=scenario, scenario_ref=scenario_ref, duration_s=duration, bus=bus, dbc=dbc,
                           lockstep=lockstep, telemetry_args=["--rerun", "off"], run_dir=Path(d),
                           extra_plant_args=plant_args, extra_controller_args=controller_args,
                           process_faults=process)
        res = run_demo(opts)
        if not res.summaries:
            return None, res.failures
        try:
            plant_log = dict(np.load(Path(d) / "plant.npz")) if "plant" in res.summaries else None
        except OSError:
            return None, res.failures
    return Outcome(res.summaries.get("plant"), res.summaries.get("controller"), plant_log, res.process_faults,
                   scenario.trajectory()), res.failures


def baselines(scenario, scenario_ref, bus, duration: float = 5.0, dbc: Path | None = None) -> dict[bool, Outcome]:
    """Runs without faults, real time and lockstep, that the cases' tracking is set against."""
    out = {}
    for lockstep in (False, True):
        outcome, _ = _run(scenario, scenario_ref, bus, duration, lockstep, [], [], [], dbc)
        if outcome is not None:
            out[lockstep] = outcome
    return out
