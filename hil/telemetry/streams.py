"""Opening telemetry for one process: one Rerun ``RecordingStream`` per sink.

A single process (``hil simulate``, or one node run by hand) uses :func:`open_telemetry` (or
:func:`telemetry_from_args`) directly; ``spawn`` and ``serve`` then start their helper process
themselves (through a :class:`~hil.telemetry.session.TelemetrySession` the telemetry owns), and
``save`` writes the file directly. A child of ``hil demo`` gets ``connect=`` and ``part=`` sinks
from its parent instead and joins the parent's recording. Each sink has a stream of its own, so a
slow viewer cannot hold back a file; a ``connect`` sink whose server is not listening yet gets its
stream only once the server answers (see :mod:`hil.telemetry.flusher`).
"""

from __future__ import annotations

import itertools
import os
import time
import uuid
from collections.abc import Iterable, Sequence
from datetime import datetime
from typing import Any

from ..errors import HilError
from ..lazy import lazy_import
from .blueprint import APP_ID, default_blueprint
from .flusher import _Stream
from .groups import NullTelemetry
from .sinks import SinkSpec, default_sink_specs, parse_sink_specs, telemetry_options
from .telemetry import Notify, Telemetry, _stderr
from .viewer import url_is_listening

rr = lazy_import("rerun")  # imported when telemetry is first used, not with this module


def _new_stream(app_id: str, recording_id: str) -> rr.RecordingStream:
    # The flusher sends whole chunks and flushes after each batch, so Rerun's own batcher need
    # not wake up often (its default tick is a few ms: a hundred wake-ups a second per stream).
    return rr.RecordingStream(app_id, recording_id=recording_id, make_default=False,
                              make_thread_default=False, default_enabled=True,
                              batcher_config=rr.ChunkBatcherConfig(flush_tick=1.0))


_part_counter = itertools.count(1)


def _grpc_stream(app_id: str, recording_id: str, url: str, blueprint: Any) -> rr.RecordingStream:
    rec = _new_stream(app_id, recording_id)
    rec.set_sinks(rr.GrpcSink(url), default_blueprint=blueprint)
    if blueprint is not None:
        rec.send_recording_name(_recording_name())
    return rec


def _make_streams(node: str, specs: Sequence[SinkSpec], recording_id: str, app_id: str,
                  send_blueprint: bool, notify: Notify) -> list[_Stream]:
    blueprint = default_blueprint() if send_blueprint else None
    streams: list[_Stream] = []
    try:
        for spec in specs:
            if spec.kind == "connect":
                assert spec.url is not None
                label = f"connect={spec.url}"

                def connect(url: str = spec.url) -> rr.RecordingStream:
                    return _grpc_stream(app_id, recording_id, url, blueprint)

                if url_is_listening(spec.url):
                    streams.append(_Stream(label, "grpc", connect(), url=spec.url, connect=connect))
                else:
                    notify(f"telemetry: nothing listens at {spec.url} (start a viewer with: rerun); "
                           "its telemetry is dropped until one does")
                    streams.append(_Stream(label, "grpc", None, healthy=False, url=spec.url, connect=connect,
                                           last_error=f"nothing listens at {spec.url}",
                                           next_probe=time.monotonic() + 1.0))
                continue
            rec = _new_stream(app_id, recording_id)
            if spec.kind == "save":
                assert spec.path is not None
                rec.set_sinks(rr.FileSink(spec.path), default_blueprint=blueprint)
                streams.append(_Stream(f"save={spec.path}", "file", rec, path=spec.path))
            elif spec.kind == "part":
                assert spec.path is not None
                safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in node) or "node"
                path = spec.path / f"{safe}-{os.getpid()}-{next(_part_counter)}.rrd"
                rec.set_sinks(rr.FileSink(path))
                streams.append(_Stream(f"part={path}", "file", rec, path=path))
            else:
                raise HilError(f"internal: sink {spec} must be resolved by a TelemetrySession")
    except Exception:
        for s in streams:
            if s.rec is not None:
                s.rec.disconnect()
        raise
    return streams


def open_telemetry(node: str, specs: Iterable[str | SinkSpec] | None, recording_id: str | None = None,
                   app_id: str = APP_ID, *, send_blueprint: bool = True, notify: Notify | None = None,
                   **options: Any) -> Telemetry | NullTelemetry:
    """Telemetry for one process.

    ``specs`` are ``--rerun`` values (strings or :class:`SinkSpec`); empty means the default rule.
    A child of ``hil demo`` gets them, and ``recording_id``/``app_id``, from
    :meth:`TelemetrySession.child_args` (see :func:`telemetry_from_args`). ``spawn`` and ``serve``
    start their helper process here, owned by the returned object and handled by its ``close``.
    ``options`` go to :class:`Telemetry` (``period``, ``max_buffered_rows``, ``flush_timeout``,
    ``close_timeout``).
    """
    notify = notify or _stderr
    parsed = _resolve(specs, notify)
    if all(s.kind == "off" for s in parsed):
        return NullTelemetry()
    if any(s.kind in ("spawn", "serve") for s in parsed):
        from .session import TelemetrySession  # here: session.py imports this module

        session = TelemetrySession(parsed, recording_id, app_id, notify=notify)
        try:
            tel = session.open(node, **options)
        except BaseException:
            session.finish()
            raise
        if isinstance(tel, Telemetry):
            tel.session = session
            tel._on_close.append(session.finish)
        return tel
    recording_id = recording_id or str(uuid.uuid4())
    streams = _make_streams(node, parsed, recording_id, app_id, send_blueprint, notify)
    if send_blueprint:
        for s in streams:
            if s.kind == "file" and s.rec is not None:
                s.rec.send_recording_name(_recording_name())
    tel = Telemetry(node, streams, recording_id=recording_id, app_id=app_id, notify=notify, **options)
    saved = [s.path for s in streams if s.label.startswith("save=")]
    if saved:
        def tell() -> None:
            for p in saved:
                notify(f"telemetry saved to {p}; open it with: rerun {p}")

        tel._on_close.append(tell)
    return tel


def _resolve(specs: Iterable[str | SinkSpec] | None, notify: Notify) -> list[SinkSpec]:
    parsed = parse_sink_specs(specs)
    if parsed:
        return parsed
    parsed = default_sink_specs()
    what = ("a display exists: starting the Rerun viewer" if parsed[0].kind == "spawn"
            else f"no display: saving to {parsed[0].path}")
    notify(f"telemetry: {what} (choose with --rerun spawn|connect|serve|save=PATH.rrd|off)")
    return parsed


def telemetry_from_args(node: str, args: Any, **options: Any) -> Telemetry | NullTelemetry:
    """:func:`open_telemetry` from a namespace filled by :func:`add_telemetry_arguments`."""
    opts = telemetry_options(args)
    return open_telemetry(node, opts.specs, opts.recording_id, opts.app_id,
                          send_blueprint=opts.send_blueprint, **options)


def _recording_name() -> str:
    return f"ehs_hil {datetime.now().strftime('%Y-%m-%d %H:%M:%S')}"
