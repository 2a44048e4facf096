"""The yardstick for `hil simulate`: the paper's 130 s run as a straightforward pure-Python script.

One file, plain floats, no classes, no project imports: what an engineer would write first. Like
`hil simulate` it keeps a row per control step and prints the same table figures from them (RMS
and max error per period, the range of u, the median |d_hat - d| where |u| > 1.5 V in the 2nd
period), which must equal `hil simulate`'s (3.503 mm RMS in the 2nd period): the comparison is
between two programs that compute the same thing.

    python tests/benchmarks/plain_loop.py
"""

import math

# plant (paper values, NOTES.md)
PS, RHO, CD, W, AP, CTP = 7e6, 850.0, 0.6, 2.5e-2, 3e-4, 2e-12
BETA, VT, MT, BP, K, KV = 700e6, 6e-5, 250.0, 100.0, 75.0, 1e-5
DL, DR = -1.1, 0.9
# controller
LAM, KAPPA, PHI, ULIM = 8.0, 1.0, 0.5, 10.0
CENTRES = [-0.5, -0.1, -0.05, 0.0, 0.05, 0.1, 0.5]
DT, TC, SUB, N = 1 / 800, 1 / 400, 2, 52000

f = 4 * BETA / (VT * MT)
a0, a1 = f * CTP * K, K / MT + f * AP ** 2 + f * CTP * BP
a2 = BP / MT + 4 * BETA * CTP / VT
b_sqrt = f * AP * CD * W * KV / math.sqrt(RHO)
c0, c1 = LAM * LAM, 2 * LAM
comp, gain = 4 * BETA / VT, CD * W * KV / math.sqrt(RHO)
x = v = pl = 0.0
rules = [0.0] * 7
period = 2 * math.pi / 0.1
rows = []


def deriv(x, v, pl, g, s):
    d = PS - s * pl
    q = g * math.sqrt(d) if d > 0 else 0.0
    return v, (AP * pl - BP * v - K * x) / MT, comp * (q - AP * v - CTP * pl)


for k in range(N):
    t = k * TC
    a = (AP * pl - BP * v - K * x) / MT
    sn, cs = math.sin(0.1 * t), math.cos(0.1 * t)
    xd, xd1, xd2, xd3 = 0.5 * sn, 0.05 * cs, -0.005 * sn, -0.0005 * cs
    ex, ev, ea = x - xd, v - xd1, a - xd2
    e = ea + c1 * ev + c0 * ex
    num = a0 * x + a1 * v + a2 * a + xd3 - c1 * ea - c0 * ev
    su = 1.0 if num > 0 else (-1.0 if num < 0 else 0.0)
    load = (MT * a + BP * v + K * x) / AP
    u_hat = num / (b_sqrt * math.sqrt(max(PS - su * load, 0.01 * PS)))
    if u_hat <= CENTRES[0]:
        i, wl, wh = 0, 1.0, 0.0
    elif u_hat >= CENTRES[-1]:
        i, wl, wh = 5, 0.0, 1.0
    else:
        i = 0
        while u_hat >= CENTRES[i + 1]:
            i += 1
        wh = (u_hat - CENTRES[i]) / (CENTRES[i + 1] - CENTRES[i])
        wl = 1 - wh
    d_hat = rules[i] * wl + rules[i + 1] * wh
    rules[i] -= PHI * e * TC * wl
    rules[i + 1] -= PHI * e * TC * wh
    u = max(-ULIM, min(ULIM, u_hat + d_hat - KAPPA * e))
    d = DL if u <= DL else (DR if u >= DR else u)
    rows.append((t, x, xd, u, d_hat, d, u_hat, e, v, a, PS, pl))
    opening = u - d
    g, s = gain * opening, (1.0 if opening > 0 else (-1.0 if opening < 0 else 0.0))
    for _ in range(SUB):
        k1 = deriv(x, v, pl, g, s)
        k2 = deriv(x + DT / 2 * k1[0], v + DT / 2 * k1[1], pl + DT / 2 * k1[2], g, s)
        k3 = deriv(x + DT / 2 * k2[0], v + DT / 2 * k2[1], pl + DT / 2 * k2[2], g, s)
        k4 = deriv(x + DT * k3[0], v + DT * k3[1], pl + DT * k3[2], g, s)
        x += DT / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v += DT / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        pl += DT / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])

first = [r[1] - r[2] for r in rows if r[0] < period]
second = [r[1] - r[2] for r in rows if period <= r[0] < 2 * period]
dev = sorted(abs(r[4] - r[5]) for r in rows if period <= r[0] < 2 * period and abs(r[3]) > 1.5)
us = [r[3] for r in rows]
for name, errs in (("1st", first), ("2nd", second)):
    rms = math.sqrt(sum(e * e for e in errs) / len(errs))
    print(f"RMS {name} {1e3 * rms:.3f} mm, max {1e3 * max(map(abs, errs)):.3f} mm")
print(f"u {min(us):+.2f} .. {max(us):+.2f} V, median |d_hat - d| {dev[len(dev) // 2]:.5f} V")
