"""The batch kernel compiled with numba: one closed loop per run, runs spread over the cores.

The plant step (:func:`hil.plant.model.rk4_step`, :func:`~hil.plant.model.valve_flow`) and the
law's pieces (:func:`firmware_sim.control_law.sliding_terms` and the rest) are the scalar path's own
functions, compiled here: the equations have one source. What is written here is the loop around
them, as :func:`hil.simulate.run_in_process` runs it, and the online metrics.
"""

from __future__ import annotations

import math
import types

import numba
import numpy as np

from firmware_sim import control_law as cl
from firmware_sim import fuzzy

from ..plant import model
from .layout import (
    DIVERGED_X_M,
    ESTIMATE_MIN_ABS_U_V,
    HIST_BINS,
    HIST_HI,
    HIST_LO,
    Col,
    Metric,
)

_jit = numba.njit(cache=True)


def _compile(fn, **compiled):
    """``fn`` compiled, the functions it calls by global name bound to their compiled versions."""
    return _jit(types.FunctionType(fn.__code__, {**fn.__globals__, **compiled}, fn.__name__, fn.__defaults__))


rk4_step = _jit(model.rk4_step)
dead_zone_d = _jit(model.dead_zone_d)
valve_flow = _compile(model.valve_flow, dead_zone_d=dead_zone_d)
sliding_terms = _jit(cl.sliding_terms)
saturate = _jit(cl.saturate)
exact_inverse_d = _jit(cl.exact_inverse_d)
pid_command = _jit(cl.pid_command)
active_rules = _jit(fuzzy.active_rules)

_C1, _C2, _C3 = np.uint64(0x9E3779B97F4A7C15), np.uint64(0xD1B54A32D192ED03), np.uint64(0x8CB92BA72F3D8DD7)
_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11, _ONE = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11), np.uint64(1)
_LOG_LO = math.log(HIST_LO)
_BIN_SCALE = (HIST_BINS - 1) / (math.log(HIST_HI) - math.log(HIST_LO))


@_jit
def _mix(z):
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@_jit
def _gaussian(seed, step, signal):
    """hil.plant.sensors.gaussian, in uint64 arithmetic (it wraps as the Python version masks)."""
    off1 = np.uint64(step) * _C2 + np.uint64(2 * signal) * _C3
    off2 = np.uint64(step) * _C2 + np.uint64(2 * signal + 1) * _C3
    h1 = _mix(seed * _C1 + off1)
    h2 = _mix(seed * _C1 + off2)
    u1 = float((h1 >> _S11) + _ONE) * 2.0 ** -53
    u2 = float(h2 >> _S11) * 2.0 ** -53
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


@_jit
def _read_sensors(p, seed, step, true, lagged, out):
    """hil.plant.sensors.SensorReader.read for one run."""
    for c in range(3):
        base = Col.sd0 + 4 * c
        sd, bias, res, alpha = p[base], p[base + 1], p[base + 2], p[base + 3]
        lagged[c] += alpha * (true[c] - lagged[c])
        y = lagged[c] + bias
        if sd != 0.0:
            y += sd * _gaussian(seed, step, c)
        if res != 0.0:
            y = math.floor(y / res + 0.5) * res
        out[c] = y


@_jit
def _supply(p, t):
    if p[Col.sup_kind] == 0.0:
        return p[Col.sup_p0]
    return p[Col.sup_p0] * (1.0 + p[Col.sup_amp] * math.sin(p[Col.sup_w] * t))


@_jit
def _hist_bin(dev):
    if dev < HIST_LO:
        return 0
    b = 1 + int((math.log(dev) - _LOG_LO) * _BIN_SCALE)
    return b if b < HIST_BINS else HIST_BINS - 1


@numba.njit(cache=True, parallel=True)
def run_group(table, centres, seeds, dt, substeps, n_control, control_dt, trace_slot, traces, metrics, hist):
    n_runs = table.shape[0]
    for i in numba.prange(n_runs):
        _run_one(table[i], centres[i], seeds[i], dt, substeps, n_control, control_dt, trace_slot[i], traces,
                 metrics[i], hist[i])


@_jit
def _run_one(p, cen, seed, dt, substeps, n_control, control_dt, slot, traces, m, hist):
    law = int(p[Col.law])
    area, damping, stiffness, leak = p[Col.area], p[Col.damping], p[Col.stiffness], p[Col.leak]
    inv_m, comp, flow_gain = p[Col.inv_m], p[Col.comp], p[Col.flow_gain]
    dl, dr = p[Col.dl], p[Col.dr]
    a0, a1, a2, bps, ps_nom = p[Col.a0], p[Col.a1], p[Col.a2], p[Col.bps], p[Col.ps_nom]
    mass, cdamp, cstiff, carea, min_drop = (p[Col.mass], p[Col.cdamp], p[Col.cstiff], p[Col.carea],
                                            p[Col.min_drop])
    c0, c1, kappa, phi, u_limit = p[Col.c0], p[Col.c1], p[Col.kappa], p[Col.phi], p[Col.u_limit]
    period = p[Col.period]
    sine = p[Col.tr_kind] == 0.0
    amp, w, phase, off, pos = p[Col.tr_amp], p[Col.tr_w], p[Col.tr_phase], p[Col.tr_off], p[Col.tr_pos]
    ideal = p[Col.ideal] != 0.0
    x, v, pl = p[Col.x0], p[Col.v0], p[Col.pl0]
    rules = np.zeros(cen.shape[0])
    integral = 0.0
    true = np.empty(3)
    lagged = np.empty(3)
    reading = np.empty(3)
    h = 0.5 * dt
    a = (area * pl - damping * v - stiffness * x) * inv_m
    if not ideal:
        true[0], true[1], true[2] = x, v, a
        lagged[:] = true
        _read_sensors(p, seed, 0, true, lagged, reading)
    m[Metric.UMIN], m[Metric.UMAX] = np.inf, -np.inf
    for k in range(n_control):
        t = k * control_dt
        if not (abs(x) < DIVERGED_X_M and abs(v) < DIVERGED_X_M * 1e3 and abs(pl) < 1e12):
            m[Metric.DIVERGED] = 1.0
            m[Metric.DIVERGED_AT] = t
            return
        a = (area * pl - damping * v - stiffness * x) * inv_m
        if sine:
            s = math.sin(w * t + phase)
            c = math.cos(w * t + phase)
            xd, xd1, xd2, xd3 = off + amp * s, amp * w * c, -amp * w * w * s, -amp * w * w * w * c
        else:
            xd, xd1, xd2, xd3 = pos, 0.0, 0.0, 0.0
        if ideal:
            y0, y1, y2 = x, v, a
        else:
            y0, y1, y2 = reading[0], reading[1], reading[2]
        # the law (firmware_sim.laws)
        if law == 3:  # pid
            raw, integral = pid_command(p[Col.kp], p[Col.ki], p[Col.kd], p[Col.kv], p[Col.ka],
                                        p[Col.i_limit], control_dt, integral, y0, y1, xd, xd1, xd2)
            u_hat, d_hat, e = raw, 0.0, y0 - xd
        else:
            u_hat, e = sliding_terms(a0, a1, a2, bps, ps_nom, mass, cdamp, cstiff, carea, min_drop, c0, c1,
                                     y0, y1, y2, xd, xd1, xd2, xd3)
            if law == 0:  # fuzzy
                j, w_lo, w_hi = active_rules(cen, u_hat)
                d_hat = rules[j] * w_lo + rules[j + 1] * w_hi
                gain = phi * e * control_dt
                rules[j] -= gain * w_lo
                rules[j + 1] -= gain * w_hi
                raw = u_hat + d_hat - kappa * e
            elif law == 1:  # nocomp
                d_hat = 0.0
                raw = u_hat - kappa * e
            else:  # inverse
                want = u_hat - kappa * e
                d_hat = exact_inverse_d(want, p[Col.inv_dl], p[Col.inv_dr])
                raw = want + d_hat
        saturated = raw > u_limit or raw < -u_limit
        u = saturate(raw, u_limit)
        d = dead_zone_d(u, dl, dr)
        # the row, as hil.simulate records it, and the metrics (hil.metrics) online
        err = x - xd
        if slot >= 0:
            tr = traces[slot, k]
            tr[0], tr[1], tr[2], tr[3], tr[4], tr[5] = t, x, xd, u, d_hat, d
            tr[6], tr[7], tr[8], tr[9], tr[10], tr[11] = u_hat, e, v, a, _supply(p, t), pl
        if t < period:
            m[Metric.SUM2_1] += err * err
            m[Metric.N_1] += 1.0
            m[Metric.MAX_1] = max(m[Metric.MAX_1], abs(err))
        elif t < 2.0 * period:
            m[Metric.SUM2_2] += err * err
            m[Metric.N_2] += 1.0
            m[Metric.MAX_2] = max(m[Metric.MAX_2], abs(err))
            if abs(u) > ESTIMATE_MIN_ABS_U_V:
                hist[_hist_bin(abs(d_hat - d))] += 1
        m[Metric.UMIN] = min(m[Metric.UMIN], u)
        m[Metric.UMAX] = max(m[Metric.UMAX], u)
        if saturated:
            m[Metric.NSAT] += 1.0
        m[Metric.ROWS] += 1.0
        # the plant, u held over the control period
        g, sg = valve_flow(flow_gain, dl, dr, u)
        for jj in range(substeps):
            ts = (k * substeps + jj) * dt
            x, v, pl = rk4_step(area, damping, stiffness, leak, inv_m, comp, g, sg, x, v, pl,
                                _supply(p, ts), _supply(p, ts + h), _supply(p, ts + dt), dt)
            if not ideal:
                true[0], true[1], true[2] = x, v, (area * pl - damping * v - stiffness * x) * inv_m
                _read_sensors(p, seed, k * substeps + jj + 1, true, lagged, reading)
