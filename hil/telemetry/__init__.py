"""Rerun telemetry: interchangeable sinks behind one small interface.

The nodes only see :class:`Telemetry` (or :class:`NullTelemetry` for ``--rerun off``)::

    tel = telemetry_from_args("plant", args)        # or open_telemetry("plant", ["save=run.rrd"])
    grp = tel.group("plant", ["position/x", "velocity/x_dot"])   # /plant/position/x, ...
    grp.append(sim_time_ns, (x, x_dot))             # hot path: one deque append
    tel.state("plant", sim_time_ns, "Running")      # /plant/state
    tel.close()

A parent that starts several processes (``hil demo``) makes them log into one recording with a
:class:`TelemetrySession`::

    with TelemetrySession(args.rerun) as session:
        children = [start(cmd + session.child_args()) for cmd in ...]
        ...wait for the children...
    # leaving the block merges part files into the save= file and stops servers

See :mod:`hil.telemetry.sinks` for the sink kinds and :mod:`hil.telemetry.session` for how each
kind gets two processes into one recording. The hot path is in :mod:`hil.telemetry.groups`, the
thread that sends to Rerun in :mod:`hil.telemetry.flusher`.
"""

from .blueprint import APP_ID, CONTROLLER, CONTROLLER_SIGNALS, PLANT, PLANT_SIGNALS, default_blueprint, entity
from .groups import Group, NullGroup, NullTelemetry
from .merge import merge_recordings
from .reader import Recording, read_recording
from .session import TelemetrySession
from .sinks import (
    SinkSpec,
    add_telemetry_arguments,
    default_sink_specs,
    parse_sink_specs,
    resolve_sink_specs,
    telemetry_options,
)
from .streams import open_telemetry, telemetry_from_args
from .telemetry import Telemetry

__all__ = [
    "APP_ID",
    "CONTROLLER",
    "CONTROLLER_SIGNALS",
    "PLANT",
    "PLANT_SIGNALS",
    "Group",
    "NullGroup",
    "NullTelemetry",
    "Recording",
    "SinkSpec",
    "Telemetry",
    "TelemetrySession",
    "add_telemetry_arguments",
    "default_blueprint",
    "default_sink_specs",
    "entity",
    "merge_recordings",
    "open_telemetry",
    "parse_sink_specs",
    "read_recording",
    "resolve_sink_specs",
    "telemetry_from_args",
    "telemetry_options",
]
