"""``hil demo``: plant and controller firmware as two processes on a CAN bus, with a summary."""

from __future__ import annotations

import math
from pathlib import Path

from ..bus.config import add_bus_arguments, bus_config_from_args
from ..demo import DemoOptions, DemoResult, run_demo
from ..errors import HilError, NodeFailure
from ..metrics import compute_metrics, format_table
from ..scenario import load_scenario
from ..telemetry import TelemetrySession, add_telemetry_arguments, check_ab_mode
from . import add_parser
from .common import add_law_argument, add_scenario_argument
from .controller import add_trigger_arguments
from .plant import add_timing_arguments, plant_timing_config


def add_subparser(subparsers) -> None:
    p = add_parser(
        subparsers, "demo",
        description="Start the plant emulator and the controller firmware as separate processes on a fresh "
                    "channel of the bus, run the scenario, stop both cleanly and print a summary.")
    add_scenario_argument(p)
    add_bus_arguments(p)
    p.add_argument("--lockstep", action="store_true",
                   help="the plant sends a sample per control period and waits for its command before integrating "
                        "on: deterministic, as fast as the bus allows")
    add_trigger_arguments(p)
    add_timing_arguments(p)
    add_law_argument(p)
    p.add_argument("--export", type=Path, metavar="RUN.csv", help="write the same CSV columns as hil simulate")
    p.add_argument("--can-log", type=Path, metavar="PATH",
                   help="record every frame on the bus; format from the extension (.blf, .asc, .log, .csv)")
    p.add_argument("--realtime-priority", action="store_true", help="try SCHED_FIFO in both nodes (when permitted)")
    p.add_argument("--fault", action="append", metavar="SPEC",
                   help="inject a fault, repeatable: into the frames of a message (KIND:TARGET[:K=V,...][@T0-T1], "
                        "given to the node that sends it) or into a node process (kill:NODE@T, stop:NODE@T:MS, "
                        "restart:NODE@T); the kinds are in the README")
    p.add_argument("--pin", action="store_true",
                   help="run each node's loop on a CPU of its own (the first two this process may use): measured "
                        "here, it lowers the real-time latency (see the README)")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write the paper's four panels as PNG")
    p.add_argument("--report-dir", type=Path, metavar="DIR",
                   help="keep both nodes' reports and records here (plant.json, controller.json, plant.npz, "
                        "controller.npz); by default they go to a temporary directory that is removed")
    add_telemetry_arguments(p)
    p.set_defaults(func=run)


def _dur(v: float | None) -> str:
    if v is None:
        return "n/a"
    return f"{v * 1e6:.0f} us" if v < 1e-3 else f"{v * 1e3:.2f} ms"


def _us(stats: dict | None, key: str) -> str:
    return _dur((stats or {}).get(key))


def format_summary(res: DemoResult, opts: DemoOptions) -> str:
    out = []
    c = res.reports.get("controller")
    mode = "lockstep" if opts.lockstep else "real time"
    if c is not None and not opts.lockstep:
        mode += f", {c['trigger']}-triggered controller"
    out.append(f"hil demo: {opts.scenario.name}, {opts.duration_s:g} s, {mode}, bus {res.bus.describe()}")
    if res.record is not None and len(res.record):
        r = res.record
        err = r["x"] - r["x_d"]
        err = err[~(err != err)]
        if err.size:
            rms = math.sqrt(float((err * err).mean()))
            line = (f"tracking error: RMS {rms * 1e3:.3f} mm, max {abs(err).max() * 1e3:.3f} mm over {len(r)} "
                    "control periods, each joined with the plant's sample it used")
            if res.plant_tracking_rms_m is not None:
                line += f"; the plant's own record at every step: RMS {res.plant_tracking_rms_m * 1e3:.3f} mm"
            out.append(line)
    rows = [("node", "state", "sent", "received", "rejected", "unknown id", "own echoes", "exit")]
    for kind in ("plant", "controller"):
        rep = res.reports.get(kind)
        if rep is None:
            rows.append((kind, "no report", "", "", "", "", "", str(res.exit_status.get(kind))))
            continue
        b = rep["bus"]
        rows.append((kind, rep["state"], str(b["sent_total"]), str(b["received_total"]),
                     str(b["rejected_total"] - b["codec"]["unknown_id"]), str(b["codec"]["unknown_id"]),
                     str(b["codec"]["own_frame"]), str(res.exit_status.get(kind))))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    out += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    for kind in ("plant", "controller"):
        rep = res.reports.get(kind)
        if rep is None:
            continue
        reasons = {k: v for k, v in rep["bus"]["codec"].items()
                   if v and k not in ("rx_accepted", "own_frame", "tx_sent", "rejected")}
        if reasons:
            out.append(f"  {kind} codec counters: " + ", ".join(f"{k} {v}" for k, v in reasons.items()))
    p = res.reports.get("plant")
    if p is not None:
        out += plant_lines(p)
    if c is not None and c["mode"] == "realtime":
        age = c.get("sample_age_s") or {}
        out.append(f"controller ({c['trigger']}): sample age at use p50 {_us(age, 'p50')}, p99 {_us(age, 'p99')}, "
                   f"max {_us(age, 'max')} (part of the latency); stale periods {c['stale_periods']}, "
                   f"periods skipped in host stalls {c['skipped_periods']}, overruns {c['loop_overruns']}, "
                   f"stale-sensor fail-safe events {c['stale_sensor_events']}"
                   + (f", period jitter p99 {_us(c['jitter_s'], 'p99')}" if c.get("jitter_s") else ""))
    out += fault_lines(res)
    ab = format_ab(res.reports)
    if ab:
        out.append(ab)
    if res.can_log is not None:
        out.append(f"CAN log: {res.can_log_frames} frames written to {res.can_log}")
    out.append(f"wall time {res.wall_time_s:.1f} s")
    return "\n".join(out)


def fault_lines(res: DemoResult) -> list[str]:
    """What was injected: each frame fault with how many frames it changed, each process fault with when."""
    out = []
    for kind in ("plant", "controller"):
        for f in (res.reports.get(kind) or {}).get("faults") or []:
            out.append(f"fault {f['fault']} (by the {kind}): {f['injected']} frames")
    for f in res.process_faults:
        out.append(f"fault {f['fault']}: " + (f"done at {f['at_s']:.3f} s" if f["done"] else f"not done ({f['why']})"))
    return out


def split_faults(texts: list[str], lockstep: bool) -> tuple[list[str], list[str], list]:
    """``--fault`` specs by who applies them: the plant's and the controller's args, and the process faults."""
    from ..bus.codec import load_database
    from ..bus.faults import parse_fault

    db = load_database()
    plant, controller, process = [], [], []
    for text in texts:
        spec = parse_fault(text, db)
        if spec.is_process:
            if lockstep:
                raise HilError(f"--fault {text!r}: process faults need real time (in lockstep the plant would wait "
                               "for a command that cannot come): leave out --lockstep")
            process.append(spec)
        else:
            (plant if spec.sender == "Plant" else controller).extend(["--fault", text])
    return plant, controller, process


def plant_lines(p: dict) -> list[str]:
    """The plant's timing figures: deadline misses, latency, command intervals, watchdog."""
    out = []
    periods = max(1, p["control_periods"])
    out.append(f"deadline misses: {p['deadline_misses']} of {p['control_periods']} control periods "
               f"({100 * p['deadline_misses'] / periods:.3f} %), {p['deadline_misses_in_stalls']} during host stalls "
               f"of the plant; a miss is {p['deadline_definition']}")
    lat = p["latency_s"]
    model = p.get("latency_model_s")
    out.append("sensor-to-command latency" + (f" (lockstep model {_dur(model)})" if model is not None else
                                               " (the sample's instant to the command's receive timestamp)")
               + f": p50 {_us(lat, 'p50')}, p99 {_us(lat, 'p99')}, max {_us(lat, 'max')}; "
               f"{p['commands_over_budget']} of {p['commands']} commands over the {_dur(p['latency_budget_s'])} budget"
               + (f", {p['commands_unmatched']} answering no recent sample" if p["commands_unmatched"] else ""))
    if p["mode"] == "realtime":
        iv, jit = p["command_interval_s"], p["command_interval_jitter_s"]
        out.append(f"command interval at the plant: p50 {_us(iv, 'p50')}, p99 {_us(iv, 'p99')}, max {_us(iv, 'max')}; "
                   f"jitter p50 {_us(jit, 'p50')}, p99 {_us(jit, 'p99')}")
    if p.get("jitter_s"):
        out.append(f"plant period jitter: p50 {_us(p['jitter_s'], 'p50')}, p99 {_us(p['jitter_s'], 'p99')}, "
                   f"max {_us(p['jitter_s'], 'max')}; steps skipped in host stalls {p['skipped_steps']}")
    trips = p["watchdog_trips"]
    for trip in trips[:3]:
        out.append(f"plant watchdog: valve driven to 0 V at t = {trip['t']:.4f} s, "
                   f"{trip['since_last_command_ms']:.1f} ms after the last command")
    if len(trips) > 3:
        out.append(f"plant watchdog: {len(trips) - 3} more trips, the last at t = {trips[-1]['t']:.4f} s; "
                   f"{p['watchdog_recoveries']} recoveries in all")
    return out


def format_ab(reports: dict) -> str | None:
    """The ``--rerun-ab`` comparison: loop work and deadline misses with telemetry on and off."""
    p, c = reports.get("plant") or {}, reports.get("controller") or {}
    ab = p.get("telemetry_ab") or c.get("telemetry_ab")
    if not ab:
        return None
    out = [f"telemetry on against off, in alternate windows of {ab['period_s']:g} s "
           f"(the first {ab['settle_s']:g} s of each not counted):"]
    for kind, rep in (("plant", p), ("controller", c)):
        split = rep.get("telemetry_ab")
        if not split or not split["on"]["steps"] or not split["off"]["steps"]:
            continue
        on, off = split["on"]["work_s"], split["off"]["work_s"]
        out.append(f"  {kind} work per step: p50 {_us(on, 'p50')} against {_us(off, 'p50')} "
                   f"({100 * (on['p50'] / off['p50'] - 1):+.1f} %), mean {_us(on, 'mean')} against "
                   f"{_us(off, 'mean')} ({100 * (on['mean'] / off['mean'] - 1):+.1f} %), "
                   f"p99 {_us(on, 'p99')} against {_us(off, 'p99')}; {split['on']['steps']} and "
                   f"{split['off']['steps']} steps")
    split = p.get("telemetry_ab")
    if split:
        on, off = split["on"], split["off"]
        out.append(f"  deadline misses: {on['deadline_misses']} of {on['control_periods']} periods with "
                   f"telemetry ({on['deadline_misses_in_stalls']} in host stalls), {off['deadline_misses']} of "
                   f"{off['control_periods']} without ({off['deadline_misses_in_stalls']} in host stalls)")
    return "\n".join(out)


def _print_results(res, opts, args, scenario, duration) -> None:
    print(format_summary(res, opts))
    if args.report_dir:
        print(f"node reports and records in {args.report_dir}")
    if res.record is not None and len(res.record):
        period = scenario.trajectory().period_s
        if period is not None and duration > period:
            print(format_table([compute_metrics(res.record, period)]))
        if args.export:
            print(f"wrote {res.record.write_csv(args.export)}")
        if args.plots:
            from ..plots import write_plots

            for path in write_plots([res.record], args.plots, name=f"{scenario.name}-demo"):
                print(f"wrote {path}")


def run(args) -> int:
    scenario = load_scenario(args.scenario)
    bus = bus_config_from_args(args)
    duration = args.duration or scenario.spec.run.duration_s
    check_ab_mode(args)
    plant_timing_config(args)  # a refused combination fails before anything starts
    plant_args = ["--latency", repr(args.latency * 1e3), "--miss-tolerance", repr(args.miss_tolerance * 1e3)]
    if args.latency_budget is not None:
        plant_args += ["--latency-budget", repr(args.latency_budget * 1e3)]
    controller_args = ["--trigger", args.trigger, "--trigger-timeout", repr(args.trigger_timeout * 1e3)]
    plant_faults, controller_faults, process_faults = split_faults(args.fault or [], args.lockstep)
    plant_args += plant_faults
    controller_args += controller_faults
    if args.max_sample_age is not None:
        controller_args += ["--max-sample-age", repr(args.max_sample_age * 1e3)]
    with TelemetrySession.for_parent(args.rerun, ab_period_s=args.rerun_ab) as session:
        opts = DemoOptions(scenario=scenario, scenario_ref=args.scenario, duration_s=duration, bus=bus,
                           allow_network=args.allow_network, lockstep=args.lockstep,
                           law=args.law, realtime_priority=args.realtime_priority,
                           pin=args.pin,
                           can_log=args.can_log, telemetry_args=session.child_args(),
                           run_dir=args.report_dir, extra_plant_args=plant_args,
                           extra_controller_args=controller_args, process_faults=process_faults)
        res = run_demo(opts)
        _print_results(res, opts, args, scenario, duration)
        if not res.interrupted:
            session.hold()  # `--rerun serve`: the web viewer stays up until Ctrl-C
    if res.interrupted:
        raise KeyboardInterrupt
    if res.failures:
        raise NodeFailure("; ".join(res.failures))
    return 0
