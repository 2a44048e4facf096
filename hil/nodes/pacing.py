"""The real-time setup both nodes share: a pacer that rehearses, telemetry in its idle windows."""

from __future__ import annotations

from collections.abc import Callable

from ..timing import IdleWindow, Pacer, background_threads_idle


def start_pacer(period_s: float, first_step_at: float, spin_s: float, clock: Callable[[], float],
                rehearse: Callable[[], object] | None, telemetry) -> tuple[Pacer, int]:
    """A :class:`Pacer` whose first wait returns at ``first_step_at``; returns it and how many
    background threads were put under SCHED_IDLE.

    ``rehearse`` runs while the pacer spins; the telemetry flusher works in the windows where it
    sleeps, and every other thread of the process runs under SCHED_IDLE.
    """
    idle = IdleWindow(clock)
    telemetry.pace_with(idle)
    made_idle = background_threads_idle(idle.loop_tid)
    # the first wait returns at grid point 1: the grid starts one period early
    pacer = Pacer(period_s, spin_s=spin_s, start=first_step_at - period_s, clock=clock, warm=rehearse, idle=idle)
    return pacer, made_idle


def pacer_summary(pacer: Pacer | None, background_threads: int) -> dict:
    """The pacer's part of a node report."""
    return {
        "jitter_s": pacer.stats.summary() if pacer is not None else None,
        "rehearsals": pacer.warm_calls if pacer is not None else 0,
        "rehearsal_overruns": pacer.warm_overruns if pacer is not None else 0,
        "background_threads_idle": background_threads,
    }
