"""Zero-order TSK estimate of the dead-zone term d(u), as a function of the equivalent control.

Rules: "if u_hat is U_r then d_r = D_r", r = 1..N. The memberships U_r are interior triangles whose
feet sit on the neighbouring centres, and shoulders (trapezoids that stay at 1) below the first and
above the last centre. They sum to 1 everywhere, so the normalised firing strengths psi_r equal the
memberships w_r, and at most two rules fire at once: the estimator works on that pair only, which
keeps it O(1) and cheap enough for a microcontroller.
"""

from __future__ import annotations

from collections.abc import Sequence

# The paper's centres, in volts of equivalent control.
PAPER_CENTRES_V: tuple[float, ...] = (-0.50, -0.10, -0.05, 0.00, 0.05, 0.10, 0.50)


def active_rules(centres: Sequence[float], u_hat: float) -> tuple[int, float, float]:
    """The two neighbouring rules that fire at ``u_hat``: ``(i, psi_i, psi_{i+1})``.

    Outside the outer centres the shoulder rule fires alone: ``(0, 1, 0)`` or ``(N-2, 0, 1)``.
    """
    last = len(centres) - 1
    if u_hat <= centres[0]:
        return 0, 1.0, 0.0
    if u_hat >= centres[last]:
        return last - 1, 0.0, 1.0
    i = 0
    while u_hat >= centres[i + 1]:
        i += 1
    lo = centres[i]
    w_hi = (u_hat - lo) / (centres[i + 1] - lo)
    return i, 1.0 - w_hi, w_hi


def estimate(weights: Sequence[float], centres: Sequence[float], u_hat: float) -> float:
    """d_hat(u_hat) = D_hat^T Psi(u_hat)  (paper eq. "dc_vetor")."""
    i, w_lo, w_hi = active_rules(centres, u_hat)
    return weights[i] * w_lo + weights[i + 1] * w_hi
