"""The yardstick for `hil simulate`: the paper's 130 s run as a straightforward pure-Python script.

One file, plain floats, no classes, no project imports: what an engineer would write first. It
prints the RMS error over the second period, which must equal `hil simulate`'s (3.503 mm), so
the comparison is between two programs that compute the same thing.

    python tests/benchmarks/plain_loop.py
"""

import math

# plant (paper values, NOTES.md)
PS, RHO, CD, W, AP, CTP, BETA, VT, MT, BP, K, KV = 7e6, 850.0, 0.6, 2.5e-2, 3e-4, 2e-12, 700e6, 6e-5, 250.0, 100.0, 75.0, 1e-5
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
sum2 = 0.0
n2 = 0


def deriv(x, v, pl, g, s):
    d = PS - s * pl
    q = g * math.sqrt(d) if d > 0 else 0.0
    return v, (AP * pl - BP * v - K * x) / MT, comp * (q - AP * v - CTP * pl)


for k in range(N):
    t = k * TC
    a = (AP * pl - BP * v - K * x) / MT
    xd, xd1, xd2, xd3 = 0.5 * math.sin(0.1 * t), 0.05 * math.cos(0.1 * t), -0.005 * math.sin(0.1 * t), -0.0005 * math.cos(0.1 * t)
    if period <= t < 2 * period:
        sum2 += (x - xd) ** 2
        n2 += 1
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
    opening = u - (DL if u <= DL else (DR if u >= DR else u))
    g, s = gain * opening, (1.0 if opening > 0 else (-1.0 if opening < 0 else 0.0))
    for _ in range(SUB):
        k1 = deriv(x, v, pl, g, s)
        k2 = deriv(x + DT / 2 * k1[0], v + DT / 2 * k1[1], pl + DT / 2 * k1[2], g, s)
        k3 = deriv(x + DT / 2 * k2[0], v + DT / 2 * k2[1], pl + DT / 2 * k2[2], g, s)
        k4 = deriv(x + DT * k3[0], v + DT * k3[1], pl + DT * k3[2], g, s)
        x += DT / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v += DT / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        pl += DT / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])

print(f"RMS 2nd period {1e3 * math.sqrt(sum2 / n2):.3f} mm")
