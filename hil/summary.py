"""The text of the node summaries a run prints: ``hil demo``'s for both nodes, and each node's own
at the end of ``hil plant`` or ``hil controller`` run alone (the same lines, from the same dicts)."""

from __future__ import annotations

import math


def _dur(v: float | None) -> str:
    if v is None:
        return "n/a"
    return f"{v * 1e6:.0f} us" if v < 1e-3 else f"{v * 1e3:.2f} ms"


def _us(stats: dict | None, key: str) -> str:
    return _dur((stats or {}).get(key))


def format_summary(res, opts) -> str:
    """``hil demo``'s summary of a run (hil.demo.DemoResult, DemoOptions)."""
    out = []
    c = res.summaries.get("controller")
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
                line += f"; the plant's own x at every plant step: RMS {res.plant_tracking_rms_m * 1e3:.3f} mm"
            out.append(line)
    out += bus_table({kind: (res.summaries.get(kind), res.exit_status.get(kind)) for kind in ("plant", "controller")})
    p = res.summaries.get("plant")
    if p is not None:
        out += plant_lines(p)
    if c is not None:
        out += controller_lines(c)
    out += fault_lines(res)
    if res.can_log is not None:
        out.append(f"CAN log: {res.can_log_frames} frames written to {res.can_log}")
    out.append(f"wall time {res.wall_time_s:.1f} s")
    return "\n".join(out)


def fault_lines(res) -> list[str]:
    """What was injected: each frame fault with how many frames it changed, each process fault with when."""
    out = []
    for kind in ("plant", "controller"):
        for f in (res.summaries.get(kind) or {}).get("faults") or []:
            out.append(f"fault {f['fault']} (by the {kind}): {f['injected']} frames")
    for f in res.process_faults:
        out.append(f"fault {f['fault']}: " + (f"done at {f['at_s']:.3f} s" if f["done"] else f"not done ({f['why']})"))
    return out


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


def bus_table(nodes: dict[str, tuple[dict | None, int | None]]) -> list[str]:
    """Per node (kind -> (summary, exit status)): frames sent, received, rejected; the codec's counters."""
    out = []
    rows = [("node", "state", "sent", "received", "rejected", "unknown id", "own echoes", "exit")]
    for kind, (rep, status) in nodes.items():
        if rep is None:
            rows.append((kind, "no summary", "", "", "", "", "", str(status)))
            continue
        b = rep["bus"]
        rows.append((kind, rep["state"], str(b["sent_total"]), str(b["received_total"]),
                     str(b["rejected_total"] - b["codec"]["unknown_id"]), str(b["codec"]["unknown_id"]),
                     str(b["codec"]["own_frame"]), str(status)))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    out += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    for kind, (rep, _) in nodes.items():
        if rep is None:
            continue
        reasons = {k: v for k, v in rep["bus"]["codec"].items()
                   if v and k not in ("rx_accepted", "own_frame", "tx_sent", "rejected")}
        if reasons:
            out.append(f"  {kind} codec counters: " + ", ".join(f"{k} {v}" for k, v in reasons.items()))
    return out


def controller_lines(c: dict) -> list[str]:
    if c["mode"] != "realtime":
        return []
    age = c.get("sample_age_s") or {}
    return [f"controller ({c['trigger']}): sample age at use p50 {_us(age, 'p50')}, p99 {_us(age, 'p99')}, "
            f"max {_us(age, 'max')} (part of the latency); stale periods {c['stale_periods']}, "
            f"periods skipped in host stalls {c['skipped_periods']}, overruns {c['loop_overruns']}, "
            f"stale-sensor fail-safe events {c['stale_sensor_events']}"
            + (f", period jitter p99 {_us(c['jitter_s'], 'p99')}" if c.get("jitter_s") else "")]


def format_node_summary(kind: str, summary: dict, status: int) -> str:
    """What ``hil demo`` says of this node, for the node run alone."""
    out = [f"hil {kind}: {summary.get('mode', '')}, state {summary.get('state')}, exit {status}"]
    out += bus_table({kind: (summary, status)})
    out += plant_lines(summary) if kind == "plant" else controller_lines(summary)
    for f in summary.get("faults") or []:
        out.append(f"fault {f['fault']}: {f['injected']} frames")
    return "\n".join(out)
