"""The batch kernel in plain numpy: the same loop as :mod:`hil.batch.kernel_numba`, vectorised over
the runs, for machines without numba. Every branch of the scalar code becomes a ``where``; the
operations are the same, in the same order, so the runs match the scalar path as closely.
"""

from __future__ import annotations

import math

import numpy as np

from ..plant import sensors as sensor_model
from .layout import (
    DIVERGED_X_M,
    ESTIMATE_MIN_ABS_U_V,
    HIST_BINS,
    HIST_HI,
    HIST_LO,
    Col,
    Metric,
)


def _sign(a):
    return np.where(a > 0.0, 1.0, np.where(a < 0.0, -1.0, 0.0))


def _dead_zone(u, dl, dr):
    return np.where(u <= dl, dl, np.where(u >= dr, dr, u))


def _rk4(c, g, s, x, v, pl, ps0, psm, ps1, dt):
    """hil.plant.model.rk4_step on arrays."""
    area, damping, stiffness, leak, inv_m, comp = c
    h = 0.5 * dt

    def flow(ps, p):
        d = ps - s * p
        return g * np.sqrt(np.maximum(d, 0.0))  # sqrt(0) = 0: as the scalar's "if d > 0.0 else 0.0"

    k1v = (area * pl - damping * v - stiffness * x) * inv_m
    k1p = comp * (flow(ps0, pl) - area * v - leak * pl)
    x2, v2, p2 = x + h * v, v + h * k1v, pl + h * k1p
    k2v = (area * p2 - damping * v2 - stiffness * x2) * inv_m
    k2p = comp * (flow(psm, p2) - area * v2 - leak * p2)
    x3, v3, p3 = x + h * v2, v + h * k2v, pl + h * k2p
    k3v = (area * p3 - damping * v3 - stiffness * x3) * inv_m
    k3p = comp * (flow(psm, p3) - area * v3 - leak * p3)
    x4, v4, p4 = x + dt * v3, v + dt * k3v, pl + dt * k3p
    k4v = (area * p4 - damping * v4 - stiffness * x4) * inv_m
    k4p = comp * (flow(ps1, p4) - area * v4 - leak * p4)
    return (x + dt * (v + 2.0 * v2 + 2.0 * v3 + v4) / 6.0,
            v + dt * (k1v + 2.0 * k2v + 2.0 * k3v + k4v) / 6.0,
            pl + dt * (k1p + 2.0 * k2p + 2.0 * k3p + k4p) / 6.0)


def _active_rules(cen, u_hat):
    """firmware_sim.fuzzy.active_rules per run: (i, psi_i, psi_i+1)."""
    n, r = cen.shape
    rows = np.arange(n)
    # the scalar walks up while u_hat >= centres[i + 1]: i = number of interior centres <= u_hat
    i = np.minimum((cen[:, 1:r - 1] <= u_hat[:, None]).sum(axis=1), r - 2)
    lo, hi = cen[rows, i], cen[rows, i + 1]
    w_hi = (u_hat - lo) / (hi - lo)
    w_lo = 1.0 - w_hi
    below, above = u_hat <= cen[:, 0], u_hat >= cen[:, r - 1]
    i = np.where(below, 0, np.where(above, r - 2, i))
    w_lo = np.where(below, 1.0, np.where(above, 0.0, w_lo))
    w_hi = np.where(below, 0.0, np.where(above, 1.0, w_hi))
    return i, w_lo, w_hi


class _Sensors:
    def __init__(self, p, seeds):
        self.p = p
        self.seeds = seeds
        self.lagged = None

    def read(self, step, true):
        p = self.p
        if self.lagged is None:
            self.lagged = [t.copy() for t in true]
        out = []
        for c in range(3):
            base = Col.sd0 + 4 * c
            sd, bias, res, alpha = p[base], p[base + 1], p[base + 2], p[base + 3]
            self.lagged[c] = self.lagged[c] + alpha * (true[c] - self.lagged[c])
            y = self.lagged[c] + bias
            if np.any(sd != 0.0):
                y = y + np.where(sd != 0.0, sd * sensor_model.gaussian(self.seeds, step, c), 0.0)
            if np.any(res != 0.0):
                safe = np.where(res != 0.0, res, 1.0)
                y = np.where(res != 0.0, np.floor(y / safe + 0.5) * safe, y)
            out.append(y)
        return out


def run_group(table, centres, seeds, dt, substeps, n_control, control_dt, trace_slot, traces, metrics, hist):
    p = {c: table[:, c] for c in Col}
    n = table.shape[0]
    coeffs = (p[Col.area], p[Col.damping], p[Col.stiffness], p[Col.leak], p[Col.inv_m], p[Col.comp])
    area, damping, stiffness, inv_m = coeffs[0], coeffs[1], coeffs[2], coeffs[4]
    dl, dr, u_limit, period = p[Col.dl], p[Col.dr], p[Col.u_limit], p[Col.period]
    sine = p[Col.tr_kind] == 0.0
    constant_supply = p[Col.sup_kind] == 0.0
    ideal_runs = p[Col.ideal] != 0.0
    ideal = bool(np.all(ideal_runs))
    sensors = None if ideal else _Sensors([table[:, c] for c in range(table.shape[1])], seeds)

    def supply(t):
        varying = p[Col.sup_p0] * (1.0 + p[Col.sup_amp] * np.sin(p[Col.sup_w] * t))
        return np.where(constant_supply, p[Col.sup_p0], varying)

    def accel(x, v, pl):
        return (area * pl - damping * v - stiffness * x) * inv_m

    law = p[Col.law]
    is_fuzzy, is_nocomp, is_inverse, is_pid = (law == 0), (law == 1), (law == 2), (law == 3)
    x, v, pl = p[Col.x0].copy(), p[Col.v0].copy(), p[Col.pl0].copy()
    rules = np.zeros(centres.shape)
    integral = np.zeros(n)
    alive = np.ones(n, bool)
    rows = np.arange(n)
    traced = np.flatnonzero(trace_slot >= 0)
    h = 0.5 * dt
    metrics[:, Metric.UMIN], metrics[:, Metric.UMAX] = np.inf, -np.inf
    log_lo, scale = math.log(HIST_LO), (HIST_BINS - 1) / (math.log(HIST_HI) - math.log(HIST_LO))
    reading = sensors.read(0, [x, v, accel(x, v, pl)]) if sensors is not None else None
    for k in range(n_control):
        t = k * control_dt
        bad = alive & ~((np.abs(x) < DIVERGED_X_M) & (np.abs(v) < DIVERGED_X_M * 1e3) & (np.abs(pl) < 1e12))
        if bad.any():
            metrics[bad, Metric.DIVERGED] = 1.0
            metrics[bad, Metric.DIVERGED_AT] = t
            alive &= ~bad
            # a diverged run stops: its state is frozen at a finite value so that it raises nothing
            x, v, pl = np.where(alive, x, 0.0), np.where(alive, v, 0.0), np.where(alive, pl, 0.0)
        if not alive.any():
            return
        a = accel(x, v, pl)
        ph = p[Col.tr_w] * t + p[Col.tr_phase]
        s, c = np.sin(ph), np.cos(ph)
        amp, w = p[Col.tr_amp], p[Col.tr_w]
        xd = np.where(sine, p[Col.tr_off] + amp * s, p[Col.tr_pos])
        xd1 = np.where(sine, amp * w * c, 0.0)
        xd2 = np.where(sine, -amp * w * w * s, 0.0)
        xd3 = np.where(sine, -amp * w * w * w * c, 0.0)
        if reading is None:
            y0, y1, y2 = x, v, a
        else:  # the runs with ideal sensors read the true values, as their scalar runs do
            y0, y1, y2 = (np.where(ideal_runs, true, r) for true, r in zip((x, v, a), reading, strict=True))
        # the laws (firmware_sim.laws), each where its runs are
        raw, u_hat, d_hat, e = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
        if is_pid.any():
            ep = xd - y0
            integral = np.clip(integral + p[Col.ki] * ep * control_dt, -p[Col.i_limit], p[Col.i_limit])
            pid = p[Col.kp] * ep + integral + p[Col.kd] * (xd1 - y1) + p[Col.kv] * xd1 + p[Col.ka] * xd2
            raw, u_hat, e = np.where(is_pid, pid, raw), np.where(is_pid, pid, u_hat), np.where(is_pid, y0 - xd, e)
        if not is_pid.all():
            c0, c1 = p[Col.c0], p[Col.c1]
            ex, ev, ea = y0 - xd, y1 - xd1, y2 - xd2
            e_s = ea + c1 * ev + c0 * ex
            num = p[Col.a0] * y0 + p[Col.a1] * y1 + p[Col.a2] * y2 + xd3 - c1 * ea - c0 * ev
            p_load = (p[Col.mass] * y2 + p[Col.cdamp] * y1 + p[Col.cstiff] * y0) / p[Col.carea]
            drop = np.maximum(p[Col.ps_nom] - _sign(num) * p_load, p[Col.min_drop] * p[Col.ps_nom])
            uh = num / (p[Col.bps] * np.sqrt(drop))
            kappa = p[Col.kappa]
            want = uh - kappa * e_s
            if is_fuzzy.any():
                i, w_lo, w_hi = _active_rules(centres, uh)
                dh = rules[rows, i] * w_lo + rules[rows, i + 1] * w_hi
                gain = np.where(is_fuzzy, p[Col.phi] * e_s * control_dt, 0.0)
                rules[rows, i] -= gain * w_lo
                rules[rows, i + 1] -= gain * w_hi
                d_hat = np.where(is_fuzzy, dh, d_hat)
                raw = np.where(is_fuzzy, uh + dh - kappa * e_s, raw)
            raw = np.where(is_nocomp, want, raw)
            if is_inverse.any():
                di = np.where(want > 0.0, p[Col.inv_dr], np.where(want < 0.0, p[Col.inv_dl], 0.0))
                d_hat = np.where(is_inverse, di, d_hat)
                raw = np.where(is_inverse, want + di, raw)
            u_hat, e = np.where(is_pid, u_hat, uh), np.where(is_pid, e, e_s)
        saturated = (raw > u_limit) | (raw < -u_limit)
        u = np.where(raw > u_limit, u_limit, np.where(raw < -u_limit, -u_limit, raw))
        d = _dead_zone(u, dl, dr)
        err = x - xd
        if traced.size:
            sel = traced[alive[traced]]
            traces[trace_slot[sel], k] = np.column_stack(
                [np.broadcast_to(val, (n,))[sel] for val in (t, x, xd, u, d_hat, d, u_hat, e, v, a, supply(t), pl)])
        first = alive & (t < period)
        second = alive & ~(t < period) & (t < 2.0 * period)
        metrics[first, Metric.SUM2_1] += err[first] ** 2
        metrics[first, Metric.N_1] += 1.0
        metrics[first, Metric.MAX_1] = np.maximum(metrics[first, Metric.MAX_1], np.abs(err[first]))
        metrics[second, Metric.SUM2_2] += err[second] ** 2
        metrics[second, Metric.N_2] += 1.0
        metrics[second, Metric.MAX_2] = np.maximum(metrics[second, Metric.MAX_2], np.abs(err[second]))
        steady = second & (np.abs(u) > ESTIMATE_MIN_ABS_U_V)
        if steady.any():
            dev = np.abs(d_hat - d)[steady]
            b = np.where(dev < HIST_LO, 0, 1 + ((np.log(np.maximum(dev, HIST_LO)) - log_lo) * scale).astype(np.int64))
            np.add.at(hist, (np.flatnonzero(steady), np.minimum(b, HIST_BINS - 1)), 1)
        metrics[alive, Metric.UMIN] = np.minimum(metrics[alive, Metric.UMIN], u[alive])
        metrics[alive, Metric.UMAX] = np.maximum(metrics[alive, Metric.UMAX], u[alive])
        metrics[:, Metric.NSAT] += saturated & alive
        metrics[:, Metric.ROWS] += alive
        # the plant
        opening = u - d
        g, sg = p[Col.flow_gain] * opening, _sign(opening)
        for jj in range(substeps):
            ts = (k * substeps + jj) * dt
            x, v, pl = _rk4(coeffs, g, sg, x, v, pl, supply(ts), supply(ts + h), supply(ts + dt), dt)
            if sensors is not None:
                reading = sensors.read(k * substeps + jj + 1, [x, v, accel(x, v, pl)])
