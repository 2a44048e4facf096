"""A hook into a node's real-time loop for measurement tools: there is none by default.

A node calls its observer at every control period it starts, with the busy time of every loop
step, and at every deadline miss; what the observer's :meth:`LoopObserver.finish` returns goes into
the node's summary under ``observer``. The product never sets one: a measurement tool (for example
``tests/benchmarks/ab_windows.py``, which sets telemetry on and off in alternate windows of one
run) names a factory in the environment, ``HIL_LOOP_OBSERVER=module:function``, which every node
process started with that environment calls as ``function(kind, node, telemetry)`` after building
its node, before its loop.
"""

from __future__ import annotations

import importlib
import os

from ..errors import HilError

ENV = "HIL_LOOP_OBSERVER"


class LoopObserver:
    """The hooks, each a no-op. Times are the node's sim time in seconds."""

    def period(self, t_s: float) -> None:
        """A control period began at ``t_s`` (its deadline could be missed)."""

    def worked(self, t_s: float, work_s: float) -> None:
        """The loop step at ``t_s`` was busy for ``work_s`` (waiting excluded)."""

    def missed(self, t_s: float, kind: str) -> None:
        """The control period at ``t_s`` missed its deadline; ``kind`` says why (see hil.nodes.plant)."""

    def finish(self) -> dict | None:
        """After the loop, before telemetry closes: what goes into the summary, or None."""
        return None


def observer_from_env(kind: str, node, telemetry) -> LoopObserver | None:
    """The observer :data:`ENV` names, built for this node; None when it is unset (the loops then
    skip the hooks, so the default costs them nothing)."""
    spec = os.environ.get(ENV, "").strip()
    if not spec:
        return None
    module, _, name = spec.partition(":")
    try:
        factory = getattr(importlib.import_module(module), name or "observer")
    except (ImportError, AttributeError) as exc:
        raise HilError(f"{ENV}={spec}: {exc}") from None
    observer = factory(kind, node, telemetry)
    if not isinstance(observer, LoopObserver):
        raise HilError(f"{ENV}={spec}: the factory returned {type(observer).__name__}, not a LoopObserver")
    return observer
